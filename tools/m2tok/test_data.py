#!/usr/bin/env python3
"""The dataset reader on HDF5 files written in both layouts: chunks, episode split, and
refusal of malformed episodes.

usage: python -m m2tok.test_data WORKDIR
"""
import json
import sys
from pathlib import Path

import h5py
import numpy as np

from m2tok.data import build, chunks_of, read_actions
from m2tok.frame import tokenizer_frame


def main():
    work = Path(sys.argv[1])
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    paths = []
    for e in range(10):
        a = np.cumsum(rng.normal(0, 0.02, size=(30 + e, 14)), axis=0).astype(np.float32)
        p = work / f"ep{e}.hdf5"
        with h5py.File(p, "w") as f:
            if e % 2:
                f["joint_action/vector"] = a  # RoboTwin 2.0
            else:
                f["action"] = a  # RDT / released loader
                f["observations/qpos"] = a
        paths.append(p)
    assert np.array_equal(read_actions(paths[1]), read_actions(paths[1]))
    c = chunks_of(read_actions(paths[0]), 8)
    assert c.shape == (30 - 7, 8, 14) and np.array_equal(c[3], read_actions(paths[0])[3:11])
    train, val = build(work / "out", paths, k=8, val_fraction=0.2, seed=4)
    assert len(val) == 2 and not set(train) & set(val)
    tr, va = np.load(work / "out/train.npy"), np.load(work / "out/val.npy")
    assert tr.shape[1:] == (8, 14) and va.shape[1:] == (8, 14)
    assert len(tr) + len(va) == sum(30 + e - 7 for e in range(10))
    assert json.loads((work / "out/split.json").read_text())["val"] == val
    # Same seed, same split.
    assert build(work / "out2", paths, k=8, val_fraction=0.2, seed=4)[1] == val
    bad = work / "bad.hdf5"
    with h5py.File(bad, "w") as f:
        f["action"] = np.full((20, 13), 0.5, np.float32)
    for broken in (bad,):
        try:
            read_actions(broken)
            raise AssertionError("a [T, 13] episode must be refused")
        except ValueError:
            pass
    with h5py.File(bad, "w") as f:
        x = np.zeros((20, 14), np.float32)
        x[3, 2] = np.nan
        f["joint_action/vector"] = x
    try:
        read_actions(bad)
        raise AssertionError("NaN actions must be refused")
    except ValueError:
        pass
    # What a tokenizer's chunks are relative to, from its trainer's model.json or a policy's
    # vla.json: the replays feed an absolute one joint targets, any other deltas to the joints.
    for name, meta, want in (("model.json", {"representation": "absolute"}, "absolute"),
                             ("model.json", {"representation": "to_qpos"}, "to_qpos"),
                             ("model.json", {"representation": "in_chunk"}, "to_qpos"),
                             ("vla.json", {"anchor": "none"}, "absolute"),
                             ("vla.json", {"anchor": "qpos_now"}, "to_qpos")):
        d = work / f"frame_{name}_{want}_{len(meta)}_{list(meta.values())[0]}"
        d.mkdir(exist_ok=True)
        (d / name).write_text(json.dumps(meta))
        assert tokenizer_frame(d) == want, (name, meta, tokenizer_frame(d))
    assert json.loads((work / "out/split.json").read_text())["representation"] == "absolute"
    print(f"test_data: {len(tr)} training / {len(va)} validation chunks from 10 episodes in two layouts")
    print("test_data: 1 passed, 0 failed")


if __name__ == "__main__":
    main()
