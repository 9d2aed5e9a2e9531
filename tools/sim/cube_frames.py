#!/usr/bin/env python3
"""Top-camera frames of the TransferCube scene at its start, labelled with where the cube
is: the data `vla.pretrain_vision` teaches the vision tower to see the cube with.

For each seed the joint-space scene is reset with that seed's cube pose (gym-aloha's
seeded sampler, as `aloha_demos.py` uses), settles for 10 steps, and the top camera is
rendered at the daemon's resolution (640×480, shadows off, as the closed loop renders it)
and resized as the runtime preprocesses it (PIL bicubic to the tower's size).

usage: MUJOCO_GL=egl .venv-sim/bin/python tools/sim/cube_frames.py OUT.npz --seed 2000 --count 1500 [--size 224]
writes frames [N, S, S, 3] uint8, xy [N, 2] float32 (m, table frame), seeds [N]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import aloha_demos as ad  # noqa: E402
from dm_control import mujoco  # noqa: E402
from dm_control.rl import control  # noqa: E402
from gym_aloha import utils  # noqa: E402
from gym_aloha.constants import ASSETS_DIR, DT  # noqa: E402
import gym_aloha.tasks.sim as joint_sim  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--count", type=int, default=1500)
    ap.add_argument("--size", type=int, default=224, help="the vision tower's image size (px)")
    a = ap.parse_args()
    _, _, joint_xml, joint_task, _ = ad.TASKS["transfer_cube"]
    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / joint_xml))
    physics.model.vis.quality.shadowsize = 0
    env = control.Environment(physics, ad.fast_task(joint_task)(), float("inf"), control_timestep=DT,
                              n_sub_steps=None, flat_observation=False)
    frames, xy, t0 = [], [], time.perf_counter()
    for seed in range(a.seed, a.seed + a.count):
        joint_sim.BOX_POSE[0] = utils.sample_box_pose(seed)
        ts = env.reset()
        for _ in range(10):
            ts = env.step(ts.observation["qpos"])
        im = physics.render(height=ad.FRAME_HW[0], width=ad.FRAME_HW[1], camera_id="top")
        frames.append(np.asarray(Image.fromarray(im, "RGB").resize((a.size, a.size), Image.BICUBIC, reducing_gap=None)))
        xy.append(ts.observation["env_state"][:2])
    np.savez(a.out, frames=np.stack(frames), xy=np.array(xy, np.float32),
             seeds=np.arange(a.seed, a.seed + a.count))
    print(f"{a.count} frames (seeds {a.seed}–{a.seed + a.count - 1}) in {time.perf_counter() - t0:.1f} s → {a.out}")


if __name__ == "__main__":
    main()
