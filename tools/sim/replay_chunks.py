#!/usr/bin/env python3
"""Replays demonstration chunks (from `m2tok.replay_targets`) in the joint-space
TransferCube scene, each chunk anchored at the joints measured when it starts — as the
runtime's `qpos_now` anchor applies a policy's chunks — and counts the episodes solved
(reward 4 at the last step) per representation. What no policy can beat with that
representation or tokenizer.

usage: MUJOCO_GL=egl python tools/sim/replay_chunks.py DIR   (DIR: replay_targets' output)
"""
import sys
from pathlib import Path

import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR, DT
import gym_aloha.tasks.sim as joint_sim
from gym_aloha import utils

sys.path.insert(0, str(Path(__file__).resolve().parent))
from closed_loop import HIGH, LOW, FastTask  # noqa: E402


def replay(seed, chunks):
    joint_sim.BOX_POSE[0] = utils.sample_box_pose(seed)
    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_transfer_cube.xml"))
    env = control.Environment(physics, FastTask(random=seed), time_limit=float("inf"), control_timestep=DT,
                              n_sub_steps=None, flat_observation=False)
    ts = env.reset()
    for chunk in chunks:
        q0 = np.asarray(ts.observation["qpos"], np.float32)
        for d in chunk:
            ts = env.step(np.clip(q0 + d, LOW, HIGH))
    return ts.reward == 4


def main():
    files = sorted(Path(sys.argv[1]).glob("*.npz"))
    solved = {}
    for f in files:
        z = np.load(f)
        for name in z.files:
            solved[name] = solved.get(name, 0) + int(replay(int(f.stem), z[name]))
    for name, n in solved.items():
        print(f"{name}: {n}/{len(files)} solved")


if __name__ == "__main__":
    main()
