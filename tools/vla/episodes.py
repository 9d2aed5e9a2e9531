"""Demonstration episodes with observations, as the VLA trainer reads them.

HDF5 layout (one file per episode; the RDT-style layout `m2tok.data` reads, plus frames):
  /action                    [T, 14] float32  commanded joints at 50 Hz (left arm's 6 + gripper, right's)
  /observations/qpos         [T, 14] float32  measured joints at the same steps
  /observations/images/top   [F, H, W, 3] uint8  the top camera frame, at the daemon's resolution
  /observations/images/steps [F] int64       the step each stored frame belongs to (frames are
                                              rendered only where training samples them)
  attrs: instruction (str), success (bool), task (str), seed (int)

Every check names the episode and the key: a missing key, NaN or infinite values, frames of
another shape than the run's, frame steps outside the episode, or an episode shorter than
one chunk refuse the whole dataset. Training never drops data silently.
"""
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

KEYS = ("action", "observations/qpos", "observations/images/top", "observations/images/steps")


class EpisodeError(ValueError):
    """An episode the trainer refuses; the message names the episode and the key."""


@dataclass
class Episode:
    path: Path
    action: np.ndarray  # [T, 14] float32
    qpos: np.ndarray  # [T, 14] float32
    frames: np.ndarray  # [F, H, W, 3] uint8
    frame_steps: np.ndarray  # [F] int64
    instruction: str
    success: bool


def read_episode(path, frame_hw, chunk_len):
    """One episode, checked: frames must be `frame_hw` = (height, width) RGB, and the episode
    at least `chunk_len` steps long."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        for key in KEYS:
            if key not in f:
                raise EpisodeError(f"{path.name}: missing key /{key}")
        if "instruction" not in f.attrs:
            raise EpisodeError(f"{path.name}: missing attribute instruction")
        action = np.asarray(f["action"], np.float32)
        qpos = np.asarray(f["observations/qpos"], np.float32)
        frames = np.asarray(f["observations/images/top"])
        steps = np.asarray(f["observations/images/steps"], np.int64)
        instruction = f.attrs["instruction"]
        instruction = instruction.decode() if isinstance(instruction, bytes) else str(instruction)
        success = bool(f.attrs.get("success", True))
    for key, a in (("action", action), ("observations/qpos", qpos)):
        if a.ndim != 2 or a.shape[1] != 14:
            raise EpisodeError(f"{path.name}: /{key} has shape {list(a.shape)}, expected [T, 14]")
        bad = np.argwhere(~np.isfinite(a))
        if len(bad):
            raise EpisodeError(f"{path.name}: /{key} is not finite at step {int(bad[0][0])}")
    if len(action) != len(qpos):
        raise EpisodeError(f"{path.name}: /action has {len(action)} steps, /observations/qpos {len(qpos)}")
    if len(action) < chunk_len:
        raise EpisodeError(f"{path.name}: /action has {len(action)} steps, shorter than one chunk "
                           f"({chunk_len}); refused, not skipped")
    h, w = frame_hw
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1:] != (h, w, 3):
        raise EpisodeError(f"{path.name}: /observations/images/top is {frames.dtype} {list(frames.shape)}, "
                           f"expected uint8 [F, {h}, {w}, 3]")
    if steps.shape != (len(frames),):
        raise EpisodeError(f"{path.name}: /observations/images/steps has {steps.shape[0] if steps.ndim else 0} "
                           f"entries for {len(frames)} frames")
    if len(steps) and (steps.min() < 0 or steps.max() >= len(action)):
        raise EpisodeError(f"{path.name}: /observations/images/steps reaches outside the episode's "
                           f"{len(action)} steps")
    return Episode(path, action, qpos, frames, steps, instruction, success)


def samples(ep, chunk_len):
    """(frame index, step) of every sample: each stored frame whose step starts a whole chunk."""
    return [(i, int(t)) for i, t in enumerate(ep.frame_steps) if t + chunk_len <= len(ep.action)]


def read_source(src, frame_hw, chunk_len, frames_every=1):
    """One episode from either source the trainers take: an HDF5 file in the layout above
    (its frames as stored), or one episode of a LeRobot dataset (`vla.lerobot_episodes`:
    a frame at every step, of which every `frames_every`-th is kept)."""
    from vla.lerobot_episodes import LeRobotRef, read_lerobot_episode
    if isinstance(src, LeRobotRef):
        return read_lerobot_episode(src, frame_hw, chunk_len, frames_every)
    return read_episode(src, frame_hw, chunk_len)


def split_by_episode(paths, val_fraction, seed):
    """(train, val) episode sources (HDF5 paths or LeRobot episodes): validation episodes
    share no sample with training."""
    from vla.lerobot_episodes import LeRobotRef
    paths = sorted((p if isinstance(p, LeRobotRef) else Path(p) for p in paths), key=str)
    order = np.random.default_rng(seed).permutation(len(paths))
    n_val = max(1, int(round(val_fraction * len(paths)))) if len(paths) > 1 and val_fraction > 0 else 0
    val = set(int(i) for i in order[:n_val])
    return [p for i, p in enumerate(paths) if i not in val], [p for i, p in enumerate(paths) if i in val]


def write_episode(path, action, qpos, frames, frame_steps, instruction, success=True, task="", seed=0):
    """Writes one episode in the layout above (what the demo generator and the tests use)."""
    with h5py.File(path, "w") as f:
        f["action"] = np.asarray(action, np.float32)
        f["observations/qpos"] = np.asarray(qpos, np.float32)
        frames = np.asarray(frames, np.uint8)
        # One chunk per frame, LZF-compressed (fast; rendered frames compress well).
        f.create_dataset("observations/images/top", data=frames, compression="lzf" if len(frames) else None,
                         chunks=(1, *frames.shape[1:]) if len(frames) else None)
        f["observations/images/steps"] = np.asarray(frame_steps, np.int64)
        f.attrs["instruction"] = instruction
        f.attrs["success"] = bool(success)
        f.attrs["task"] = task
        f.attrs["seed"] = int(seed)
