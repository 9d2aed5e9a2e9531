#!/usr/bin/env python3
"""Scripted bimanual demonstrations in gym-aloha's MuJoCo ALOHA scenes, recorded as joint
trajectories and replayed in the joint-space scene.

For each episode: the end-effector (mocap) scene runs a waypoint script for both
grippers; the measured joint positions and the commanded (normalised) gripper openings
form a 14-dim joint trajectory at 50 Hz; that trajectory is replayed in the joint-space
scene with the same object pose, and the episode counts as a success if the task's reward
is 4 at the **final** step (not at the first step it reaches 4). Successful episodes are
written in the HDF5 layout of `tools/vla/episodes.py` — the RDT-style `/action` and
`/observations/qpos` that `m2tok.data` reads, plus what the robot would publish: the top
camera frame at the daemon's resolution (640×480, rendered as `sim/closed_loop.py`
renders it, shadows off), the instruction and the success flag. Frames are rendered only
every `--frames-every` steps (the steps the VLA trainer samples); `--frames-every 0` skips
rendering (the tokenizer needs actions only).

`--noise SIGMA` perturbs the executed joint commands (DART, Laskey et al. 2017: a smooth
random offset of standard deviation SIGMA rad on the arm joints) while the recorded
actions stay the clean script's: the episodes then show states off the demonstrated path
and the commands that lead back to it, which a policy trained on clean episodes alone
never sees. An episode is kept only if it still succeeds.

usage: MUJOCO_GL=egl aloha_demos.py OUT_DIR [--task transfer_cube|insertion] [--episodes N]
       [--seed S] [--frames-every 10] [--noise SIGMA]
"""
import argparse
import collections
import json
from pathlib import Path

import sys
import time

import numpy as np
from commands import blend_start  # noqa: E402 (tools/sim is on the path when run as a script)
from dm_control import mujoco
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR, DT
import gym_aloha.tasks.sim as joint_sim
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask
from gym_aloha import utils
import gym_aloha.tasks.sim_end_effector as see
from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask

EPISODE_STEPS = 400  # 8 s at 50 Hz
FRAME_HW = (480, 640)  # what the simulated robot publishes (sim/closed_loop.py)
INSTRUCTIONS = {"transfer_cube": "transfer the cube to the other arm",
                "insertion": "insert the peg into the socket"}
# Height of the cube's, peg's and socket's centres once resting on the table (m).
RESTING_Z = 0.02
# Fingertip target below the cube's centre when grasping (m).
GRASP_DZ = -0.005
# Insertion: half-distance between the grippers when level, and at the end of the push (m).
# The push ends with the peg's tip pressed lightly on the pin (centres ~0.099 m apart):
# pushed on to the same point (0.0), the arms fight, the socket tips and the contact
# flickers (6 of 30 seeds ended on the pin); 0.04 and 0.045 both end on it in 40/40.
INSERT_GAP = 0.1
INSERT_END = 0.0425
PEG_Z = 0.01
PEG_GRASP_Z = 0.015
SOCKET_Z = 0.022
# Steps over which the joint commands blend from the home pose into the scripted run. The
# end-effector scene's mocap starts at a fixed pose that is not the home pose's, so its
# measured joints jump by up to 0.74 rad in the first step; replayed as commands, that jump
# is a step no chunk tokenizer reproduces (reconstructed, the first chunk overshoots and
# the arm starts 0.27 rad off the demonstrated path, where a policy never recovers).
START_BLEND = 25
# Insertion: the steps of the push in which the held peg's offset from the socket is
# measured, the distance between their centres along x (m) that counts as just before the
# peg's tip meets the socket's mouth (peg and socket 0.12 m long: 0.12 is the mouth), how
# many corrected reruns of the script are allowed, and the offset (m) below which none is.
ALIGN_STEPS = slice(282, 350)
ALIGN_DX = (0.125, 0.15)
ALIGN_PASSES = 3
ALIGN_TOL = 0.002
# Insertion: the step by which a DART perturbation has faded out (over the 40 steps before).
INSERT_NOISE_END = 280


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_quat(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(degrees) / 2
    return np.concatenate([[np.cos(h)], np.sin(h) * axis])


# Waist axes of the two arms in the table plane (m).
LEFT_BASE = np.array([-0.469, 0.5])
RIGHT_BASE = np.array([0.469, 0.5])


def yaw_towards(target, base, reach_dir):
    """Rotation about the vertical that turns an arm whose gripper points along
    `reach_dir`·x at rest towards `target` seen from its waist."""
    d = np.asarray(target[:2]) - base
    phi = np.arctan2(d[1], d[0]) - (0.0 if reach_dir > 0 else np.pi)
    phi = (phi + np.pi) % (2 * np.pi) - np.pi
    return axis_quat([0, 0, 1], np.degrees(phi))


def interpolate(waypoints, t):
    """Pose (xyz, quat, gripper) at step t along (t, xyz, quat, gripper) waypoints."""
    for (t0, p0, q0, g0), (t1, p1, q1, g1) in zip(waypoints, waypoints[1:]):
        if t0 <= t <= t1:
            f = (t - t0) / max(t1 - t0, 1)
            q = (1 - f) * q0 + f * (q1 if np.dot(q0, q1) >= 0 else -q1)
            return (1 - f) * p0 + f * p1, q / np.linalg.norm(q), (1 - f) * g0 + f * g1
    _, p, q, g = waypoints[-1]
    return p, q, g


def transfer_cube_script(obs):
    """Right gripper picks the cube from above and lifts it to a meeting point; the left
    gripper, turned 90° about its axis, takes it there; the right lets go and backs off."""
    box = obs["env_state"][:3].copy()
    box[2] = RESTING_Z  # the pose is sampled 3 cm above the table; the cube settles onto it
    left0, right0 = obs["mocap_pose_left"], obs["mocap_pose_right"]
    meet = np.array([0.0, 0.5, 0.25])
    pick_q = quat_mul(yaw_towards(box, RIGHT_BASE, reach_dir=-1), quat_mul(axis_quat([0, 1, 0], -60), right0[3:]))
    take_q = quat_mul(axis_quat([1, 0, 0], 90), left0[3:])
    meet_q = quat_mul(axis_quat([0, 1, 0], -60), right0[3:])
    w = lambda t, p, q, g: (t, np.asarray(p, float), np.asarray(q, float), float(g))
    left = [w(0, left0[:3], left0[3:], 0), w(100, meet + [-0.1, 0, -0.02], take_q, 1),
            w(270, meet + [-0.1, 0, -0.02], take_q, 1), w(300, meet + [0.02, 0, -0.02], take_q, 1),
            w(320, meet + [0.02, 0, -0.02], take_q, 0), w(375, meet + [-0.1, 0, -0.02], take_q, 0),
            w(400, meet + [-0.1, 0, -0.02], take_q, 0)]
    right = [w(0, right0[:3], right0[3:], 0), w(90, box + [0, 0, 0.08], pick_q, 1),
             w(130, box + [0, 0, GRASP_DZ], pick_q, 1), w(170, box + [0, 0, GRASP_DZ], pick_q, 0),
             # Lift slowly: the closed fingers hold the cube by friction only.
             w(215, box + [0, 0, 0.12], pick_q, 0), w(270, meet, meet_q, 0), w(320, meet, meet_q, 0),
             w(340, meet, meet_q, 1), w(375, meet + [0.1, 0, 0], meet_q, 1), w(400, meet + [0.1, 0, 0], meet_q, 1)]
    return left, right


def insertion_script(obs, peg_shift=np.zeros(3)):
    """Right gripper picks the peg, left picks the socket (each turned towards its object),
    both lift and come level at a meeting point, then close in along x so the peg enters
    the socket. `peg_shift` (m) moves the right gripper's meeting and pushing targets: the
    correction `record` measures for how the peg and socket actually sit in the grippers."""
    peg, socket = obs["env_state"][:3].copy(), obs["env_state"][7:10].copy()
    # The socket is grasped at its centre; the thin peg 5 mm above its centre (lower, the
    # fingers hit the table), so the right gripper stays 5 mm higher to keep the axes level.
    peg[2], socket[2] = PEG_GRASP_Z, SOCKET_Z
    level = np.array([0, 0, PEG_GRASP_Z - PEG_Z])
    left0, right0 = obs["mocap_pose_left"], obs["mocap_pose_right"]
    meet = np.array([0.0, 0.5, 0.15])
    # Each gripper turns towards its object to grasp it (the fingers square the object up
    # in the grasp), and turns back at the meeting point, which brings both parallel to x.
    right_meet = quat_mul(axis_quat([0, 1, 0], -60), right0[3:])
    left_meet = quat_mul(axis_quat([0, 1, 0], 60), left0[3:])
    right_pick = quat_mul(yaw_towards(peg, RIGHT_BASE, reach_dir=-1), right_meet)
    left_pick = quat_mul(yaw_towards(socket, LEFT_BASE, reach_dir=1), left_meet)
    w = lambda t, p, q, g: (t, np.asarray(p, float), np.asarray(q, float), float(g))
    left = [w(0, left0[:3], left0[3:], 0), w(100, socket + [0, 0, 0.08], left_pick, 1),
            w(140, socket, left_pick, 1), w(170, socket, left_pick, 0),
            w(230, socket + [0, 0, 0.12], left_pick, 0), w(290, meet + [-INSERT_GAP, 0, 0], left_meet, 0),
            w(350, meet + [-INSERT_END, 0, 0], left_meet, 0), w(400, meet + [-INSERT_END, 0, 0], left_meet, 0)]
    right = [w(0, right0[:3], right0[3:], 0), w(100, peg + [0, 0, 0.08], right_pick, 1),
             w(140, peg, right_pick, 1), w(170, peg, right_pick, 0),
             w(230, peg + [0, 0, 0.12], right_pick, 0), w(290, meet + level + peg_shift + [INSERT_GAP, 0, 0], right_meet, 0),
             w(350, meet + level + peg_shift + [INSERT_END, 0, 0], right_meet, 0),
             w(400, meet + level + peg_shift + [INSERT_END, 0, 0], right_meet, 0)]
    return left, right


def no_image_task(base):
    class Task(base):
        def get_observation(self, physics):
            o = collections.OrderedDict()
            o["qpos"] = self.get_qpos(physics)
            o["env_state"] = self.get_env_state(physics)
            o["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]]).copy()
            o["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]]).copy()
            o["gripper_ctrl"] = physics.data.ctrl.copy()
            return o
    return Task()


def fast_task(base):
    """The joint-space task class without its three per-step renders: the demonstrations and
    the closed loop render the top camera themselves, only at the ticks that need a frame."""

    class FastTask(base):
        def get_observation(self, physics):
            o = collections.OrderedDict()
            o["qpos"] = self.get_qpos(physics)
            o["env_state"] = self.get_env_state(physics)
            return o
    return FastTask


TASKS = {
    "transfer_cube": ("bimanual_viperx_end_effector_transfer_cube.xml", TransferCubeEndEffectorTask,
                      "bimanual_viperx_transfer_cube.xml", TransferCubeTask, transfer_cube_script),
    "insertion": ("bimanual_viperx_end_effector_insertion.xml", InsertionEndEffectorTask,
                  "bimanual_viperx_insertion.xml", InsertionTask, insertion_script),
}


def stiffen_welds(physics):
    # The default weld lets the gripper lag the mocap target by centimetres.
    physics.model.eq_solref[:] = [0.002, 1.0]
    physics.model.eq_solimp[:, :3] = [0.95, 0.99, 0.001]


def execution_noise(seed, steps, sigma, tau=10.0):
    """DART-style perturbations (rad) of the 12 arm joints, one row per step: an
    Ornstein-Uhlenbeck process with stationary standard deviation `sigma` and correlation
    time `tau` steps (0.2 s at 50 Hz), the grippers untouched. Smooth, so that the arm
    really leaves the demonstrated path (independent per-step noise averages out in the
    position loop) and the recording shows the way back."""
    rng = np.random.default_rng(10_000 + seed)
    a = np.exp(-1.0 / tau)
    n, x = np.zeros((steps, 14)), np.zeros(14)
    arm = np.ones(14, bool)
    arm[[6, 13]] = False
    for t in range(steps):
        x = a * x + np.sqrt(1 - a * a) * sigma * rng.standard_normal(14)
        n[t, arm] = x[arm]
    return n


def script_commands(task, seed, **script_args):
    """The scripted run in the end-effector scene: (joint commands [T, 14], the objects' start
    pose, the end-effector scene's final reward)."""
    ee_xml, ee_task, _, _, script = TASKS[task]
    # The end-effector tasks sample object poses from an unseeded RNG: make them the seeded
    # samplers' poses so that an episode is reproducible from its seed.
    see.sample_box_pose = lambda: utils.sample_box_pose(seed)
    see.sample_insertion_pose = lambda: utils.sample_insertion_pose(seed)
    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / ee_xml))
    stiffen_welds(physics)
    env = control.Environment(physics, no_image_task(ee_task), float("inf"), control_timestep=DT,
                              n_sub_steps=None, flat_observation=False)
    ts = env.reset()
    objects = ts.observation["env_state"].copy()
    left, right = script(ts.observation, **script_args)
    qpos, grip = [ts.observation["qpos"]], []
    ee_reward = 0.0
    for t in range(EPISODE_STEPS):
        pl, ql, gl = interpolate(left, t)
        pr, qr, gr = interpolate(right, t)
        ts = env.step(np.concatenate([pl, ql, [gl], pr, qr, [gr]]))
        qpos.append(ts.observation["qpos"])
        grip.append([gl, gr])
        ee_reward = ts.reward
    qpos, grip = np.array(qpos[:-1]), np.array(grip)
    # Joint commands: measured arm joints, commanded normalised gripper openings.
    commands = qpos.copy()
    commands[:, 6], commands[:, 13] = grip[:, 0], grip[:, 1]
    return blend_start(commands, START_BLEND), objects, ee_reward


def replay(task, objects, commands, frames_every=0):
    """The joint commands executed in the joint-space scene from the objects' start pose:
    measured joints, rewards and object poses per step, frames every `frames_every` steps."""
    _, _, joint_xml, joint_task, _ = TASKS[task]
    joint_sim.BOX_POSE[0] = objects
    jphys = mujoco.Physics.from_xml_path(str(ASSETS_DIR / joint_xml))
    jphys.model.vis.quality.shadowsize = 0  # as the closed loop renders
    jenv = control.Environment(jphys, fast_task(joint_task)(), float("inf"), control_timestep=DT,
                               n_sub_steps=None, flat_observation=False)
    ts = jenv.reset()
    measured, rewards, env_state, frames, frame_steps, render_s = [], [], [], [], [], 0.0
    for t, cmd in enumerate(commands):
        measured.append(ts.observation["qpos"])
        if frames_every and t % frames_every == 0:
            t0 = time.perf_counter()
            frames.append(jphys.render(height=FRAME_HW[0], width=FRAME_HW[1], camera_id="top"))
            render_s += time.perf_counter() - t0
            frame_steps.append(t)
        ts = jenv.step(cmd)
        rewards.append(ts.reward)
        env_state.append(ts.observation["env_state"].copy())
    frames = np.stack(frames) if frames else np.zeros((0, *FRAME_HW, 3), np.uint8)
    return {"qpos": np.array(measured, np.float32), "rewards": np.array(rewards), "env_state": np.array(env_state),
            "frames": frames, "frame_steps": np.array(frame_steps, np.int64), "render_s": render_s}


def peg_offset(env_state):
    """Mean (y, z) offset (m) of the peg's centre from the socket's over the push's last
    steps before the peg's tip reaches the socket's mouth (centres ALIGN_DX apart along x):
    the arms drift sideways as they close in, so the offset that matters is the one at the
    mouth, not the one at the meeting point."""
    d = env_state[ALIGN_STEPS, 0:3] - env_state[ALIGN_STEPS, 7:10]
    near = (d[:, 0] >= ALIGN_DX[0]) & (d[:, 0] <= ALIGN_DX[1])
    return np.array([0.0, *d[near if near.any() else slice(0, 8), 1:].mean(axis=0)])


def record(task, seed, frames_every=0, noise=0.0):
    commands, objects, ee_reward = script_commands(task, seed)
    # The recorded action stays the clean command: at a perturbed state it is the way
    # back to the demonstrated path, which is what the policy must learn to do.
    perturb = execution_noise(seed, len(commands), noise) if noise else np.zeros_like(commands)
    shift, passes = np.zeros(3), 1
    if task == "insertion":
        # The push has millimetres of clearance, less than the perturbation moves the
        # grippers: the noise fades out before the peg and socket are lined up.
        perturb *= np.clip((INSERT_NOISE_END - np.arange(len(commands))) / 40.0, 0.0, 1.0)[:, None]
        # Where the peg and the socket sit in the fingers is only known once they are
        # grasped, and a centimetre's misalignment jams the peg at the socket's mouth: the
        # script is rerun with the right gripper's approach shifted by the offset the
        # replay measured (the grasp, before the shift applies, is the same each pass).
        for _ in range(ALIGN_PASSES):
            off = peg_offset(replay(task, objects, commands + perturb)["env_state"])
            if np.abs(off).max() < ALIGN_TOL:
                break
            shift -= off
            passes += 1
            commands, objects, ee_reward = script_commands(task, seed, peg_shift=shift)
    run = replay(task, objects, commands + perturb, frames_every)
    rewards = run["rewards"]
    return {"action": commands.astype(np.float32), "qpos": run["qpos"], "frames": run["frames"],
            "frame_steps": run["frame_steps"], "render_s": run["render_s"], "objects": objects,
            "ee_final_reward": ee_reward, "final_reward": rewards[-1], "max_reward": rewards.max(),
            "script_passes": passes, "peg_shift": shift}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--task", choices=sorted(TASKS), default="transfer_cube")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames-every", type=int, default=10, help="render the top camera every N steps (0: never)")
    ap.add_argument("--noise", type=float, default=0.0,
                    help="DART perturbation of the executed arm joints (rad, standard deviation)")
    a = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from vla.episodes import write_episode
    a.out.mkdir(parents=True, exist_ok=True)
    summary = []
    for e in range(a.episodes):
        t0 = time.perf_counter()
        ep = record(a.task, a.seed + e, a.frames_every, a.noise)
        wall = time.perf_counter() - t0
        ok = ep["final_reward"] == 4
        n_frames = len(ep["frames"])
        summary.append({"episode": e, "seed": a.seed + e, "success": bool(ok), "final_reward": float(ep["final_reward"]),
                        "max_reward": float(ep["max_reward"]), "ee_final_reward": float(ep["ee_final_reward"]),
                        "frames": n_frames, "render_s": round(ep["render_s"], 3), "wall_s": round(wall, 2)})
        render = f", {n_frames} frames in {ep['render_s']:.2f} s" if n_frames else ""
        print(f"{a.task} episode {e}: final reward {ep['final_reward']} (max {ep['max_reward']}, "
              f"end-effector run {ep['ee_final_reward']}) {'success' if ok else 'failed'}; {wall:.1f} s{render}",
              flush=True)
        if ok:
            write_episode(a.out / f"{a.task}_{e:04d}.hdf5", ep["action"], ep["qpos"], ep["frames"],
                          ep["frame_steps"], INSTRUCTIONS[a.task], success=True, task=a.task, seed=a.seed + e)
    n_ok = sum(s["success"] for s in summary)
    (a.out / f"{a.task}_summary.json").write_text(json.dumps(summary, indent=1))
    print(f"{a.task}: {n_ok}/{a.episodes} successful episodes written to {a.out}")


if __name__ == "__main__":
    main()
