#!/usr/bin/env python3
"""Demonstration episodes (the `vla.episodes` HDF5 layout) → a LeRobot dataset, written with
the `lerobot` package's own dataset writer (`LeRobotDataset.create` / `add_frame` /
`save_episode` / `finalize`), so the result is what LeRobot users record and share.

Runs in the LeRobot venv (`tools/setup.sh --lerobot`: lerobot needs Python ≥ 3.12 and an
older torch than ours); the trainers read the result in the main venv with
`vla.lerobot_episodes`, which needs neither lerobot nor torch.

Features, one row per 50 Hz step (LeRobot's ALOHA naming):
  observation.images.top  the top camera frame, [480, 640, 3] (video by default, PNG with --images)
  observation.state       the 14 measured joints (rad; grippers normalised)
  action                  the 14 commanded joints
  next.done               true on the episode's last step
  next.success            the episode's success flag, on its last step
and the instruction as the frame's task. A LeRobot dataset has a camera frame at every
step, so the episodes must have been rendered at every step (`aloha_demos.py
--frames-every 1`); an episode that is not is refused, naming the episode and the key.

usage: .venv-lerobot/bin/python -m vla.to_lerobot OUT_DIR EP.hdf5 [EP.hdf5 ...]
       [--repo-id local/aloha_sim] [--images video|png] [--fps 50]
"""
import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from vla.episodes import EpisodeError, read_episode

JOINTS = [f"{side}_{j}" for side in ("left", "right")
          for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
IMAGE_KEY = "observation.images.top"


def features(frame_hw, images):
    h, w = frame_hw
    return {
        IMAGE_KEY: {"dtype": "video" if images == "video" else "image", "shape": (h, w, 3),
                    "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "action": {"dtype": "float32", "shape": (14,), "names": JOINTS},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }


def check_every_step_framed(ep):
    if len(ep.frames) != len(ep.action) or not np.array_equal(ep.frame_steps, np.arange(len(ep.action))):
        raise EpisodeError(f"{ep.path.name}: /observations/images/top has {len(ep.frames)} frames for "
                           f"{len(ep.action)} steps; a LeRobot dataset needs one at every step "
                           f"(generate with aloha_demos.py --frames-every 1)")


def write(out, paths, frame_hw=(480, 640), images="video", repo_id="local/aloha_sim", fps=50, chunk_len=1):
    """Writes the episodes of `paths` (each checked first, the whole set refused on the first
    bad one) as a LeRobot dataset at `out`; returns the number of frames written."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes = []
    for p in paths:
        ep = read_episode(p, frame_hw, chunk_len)
        check_every_step_framed(ep)
        episodes.append(ep)
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    ds = LeRobotDataset.create(repo_id, fps, features(frame_hw, images), root=out, robot_type="aloha",
                               use_videos=images == "video")
    n = 0
    for ep in episodes:
        last = len(ep.action) - 1
        for t in range(len(ep.action)):
            ds.add_frame({IMAGE_KEY: ep.frames[t], "observation.state": ep.qpos[t], "action": ep.action[t],
                          "next.done": np.array([t == last]), "next.success": np.array([t == last and ep.success]),
                          "task": ep.instruction})
        ds.save_episode()
        n += len(ep.action)
    ds.finalize()
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("episodes", type=Path, nargs="+")
    ap.add_argument("--repo-id", default="local/aloha_sim")
    ap.add_argument("--images", choices=["video", "png"], default="video",
                    help="frames as MP4 video (LeRobot's default) or lossless PNG images")
    ap.add_argument("--frame", default="480x640", help="HEIGHTxWIDTH of the stored frames")
    ap.add_argument("--fps", type=int, default=50)
    a = ap.parse_args()
    h, w = (int(x) for x in a.frame.split("x"))
    try:
        n = write(a.out, a.episodes, (h, w), a.images, a.repo_id, a.fps)
    except EpisodeError as e:
        sys.exit(f"to_lerobot: refused: {e}")
    print(f"{len(a.episodes)} episodes, {n} frames → LeRobot dataset {a.out}")


if __name__ == "__main__":
    main()
