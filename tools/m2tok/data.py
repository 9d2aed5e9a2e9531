#!/usr/bin/env python3
"""Robot trajectory datasets → M²Tok training chunks.

Reads HDF5 episodes in either layout SPEC §4 names:
- RoboTwin 2.0: `/joint_action/vector` (T × 14: left 6 joints, left gripper, right 6
  joints, right gripper);
- the RDT-style layout the released M²Tok loader reads: `/action` (T × 14), with
  `/observations/qpos`;
and LeRobot datasets (a dataset's root directory: `action` and `observation.state`, read
by `vla.lerobot_episodes` without decoding its video).
Cuts every episode into all chunks of k consecutive steps (stride 1), and splits train /
validation **by episode** with a fixed seed, so no validation chunk shares an episode
with training.

usage: python -m m2tok.data OUT_DIR EPISODE.hdf5 [EPISODE.hdf5 ...] [--k 8] [--val 0.1]
       [--seed 0] [--stride 1]
writes OUT_DIR/{train,val}.npy ([N, k, 14] float32 absolute actions) and split.json.
"""
import argparse
import json
from pathlib import Path

import h5py
import numpy as np

ACTION_KEYS = ("joint_action/vector", "action")


def _lerobot(path):
    from vla.lerobot_episodes import LeRobotRef
    return isinstance(path, LeRobotRef)


def read_actions(path):
    """The episode's [T, 14] joint actions, whichever layout it uses."""
    if _lerobot(path):
        from vla.lerobot_episodes import ACTION, read_vectors
        return read_vectors(path, ACTION)
    with h5py.File(path, "r") as f:
        for key in ACTION_KEYS:
            if key in f:
                a = np.asarray(f[key], dtype=np.float32)
                break
        else:
            raise ValueError(f"{path}: none of {ACTION_KEYS} present")
    if a.ndim != 2 or a.shape[1] != 14:
        raise ValueError(f"{path}: actions have shape {a.shape}, expected [T, 14]")
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: actions contain NaN or infinity")
    return a


def chunks_of(actions, k, stride=1):
    """All windows of k steps: [n, k, 14]; empty if the episode is shorter than k."""
    t = actions.shape[0]
    if t < k:
        return np.zeros((0, k, actions.shape[1]), np.float32)
    idx = np.arange(0, t - k + 1, stride)[:, None] + np.arange(k)[None, :]
    return actions[idx]


def split_episodes(paths, val_fraction, seed):
    order = np.random.default_rng(seed).permutation(len(paths))
    n_val = max(1, int(round(val_fraction * len(paths)))) if len(paths) > 1 else 0
    val = sorted(int(i) for i in order[:n_val])
    return [p for i, p in enumerate(paths) if i not in val], [paths[i] for i in val]


def read_qpos(path):
    """The episode's [T, 14] measured joints (`/observations/qpos`)."""
    if _lerobot(path):
        from vla.lerobot_episodes import STATE, read_vectors
        return read_vectors(path, STATE)
    with h5py.File(path, "r") as f:
        if "observations/qpos" not in f:
            raise ValueError(f"{path}: missing key /observations/qpos (needed by --to-qpos)")
        q = np.asarray(f["observations/qpos"], dtype=np.float32)
    if not np.isfinite(q).all():
        raise ValueError(f"{path}: /observations/qpos contains NaN or infinity")
    return q


def chunks_to_qpos(actions, qpos, k, stride=1):
    """Windows of k commanded steps minus the joints measured at each window's first step:
    [n, k, 14], the targets when the runtime anchors at the measured joints (qpos_now)."""
    c = chunks_of(actions, k, stride)
    return c - qpos[np.arange(0, len(c) * stride, stride)][:, None, :]


def build(out, paths, k=8, val_fraction=0.1, seed=0, stride=1, to_qpos=False):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from vla.lerobot_episodes import expand_sources
    train, val = split_episodes(expand_sources(paths), val_fraction, seed)
    for name, eps in (("train", train), ("val", val)):
        if to_qpos:
            parts = [chunks_to_qpos(read_actions(p), read_qpos(p), k, stride) for p in eps]
        else:
            parts = [chunks_of(read_actions(p), k, stride) for p in eps]
        arr = np.concatenate(parts) if parts else np.zeros((0, k, 14), np.float32)
        np.save(out / f"{name}.npy", arr.astype(np.float32))
    (out / "split.json").write_text(json.dumps({"k": k, "seed": seed, "stride": stride,
                                                "representation": "to_qpos" if to_qpos else "absolute",
                                                "train": [str(p) for p in train], "val": [str(p) for p in val]},
                                               indent=1))
    return [str(p) for p in train], [str(p) for p in val]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("episodes", nargs="+")
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--val", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--to-qpos", action="store_true",
                    help="write chunks minus the measured joints at their first step (train with "
                         "m2tok.train --representation to_qpos)")
    a = ap.parse_args()
    train, val = build(a.out, a.episodes, a.k, a.val, a.seed, a.stride, a.to_qpos)
    print(f"{len(train)} training and {len(val)} validation episodes → {a.out}")


if __name__ == "__main__":
    main()
