#!/usr/bin/env python3
"""The simulated robot in closed loop with the daemon: gym-aloha's MuJoCo TransferCube
(or, `--task insertion`, Insertion) scene (joint space, 50 Hz) publishes its top camera frame (640×480) and joint state
through the Python client, and applies the chunks it gets back, asynchronously: while a
chunk plays out at the control rate the next observation is already being served; a
chunk that arrives `d` ticks after its observation is entered at its step `d`.

Reports per episode: success (reward 4 at the final step), whether reward 4 was reached at
any tick (ACT's success criterion, `episode_outcome`), the best reward reached (the
task's stages: 1 the right gripper touches the cube, 2 lifts it, 3 both grippers hold it,
4 the left holds it alone; Insertion: 1 both grippers touch their object, 2 both lift them,
3 the peg touches the socket, 4 the peg touches the pin inside it), chunks received, deadline
misses (a chunk whose steps were all in the past on arrival, or no chunk at all when the
playing one ran out), observation-to-chunk latency, the daemon's per-stage times, and
IPC time, and the ticks held between chunks (commanding the measured joints; `--hold
last` commands the last target sent instead, as m2tokd's CAN loop and the Piper hold).
With the demo model this proves the plumbing; success needs a trained policy.

`--sync` runs the same episodes synchronously instead, the simulation paused while the
daemon answers: each chunk is played whole from its first step, then the next
observation is sent. The difference in success is what asynchronous execution costs.

`--torch MODEL_DIR` drives the same episodes synchronously with the PyTorch reference
policy (`vla.policy_pipe`, a worker in the main venv) instead of the daemon: the row that
tells a policy's failures from the runtime's. `--record FILE.npz` keeps every
`--record-every`-th observation sent (frame, joints, episode, tick), for offline token
agreement between Rust and PyTorch (`vla.agree_recorded`); with `--sync`, `--record-ticks`
records the observation of every control tick instead (also the ticks that send none),
for offline speculative-decoding acceptance at any chunk delay (`vla.replay_dir`).
`--dagger DIR` (with `--sync`, and with `--delay D` the states a fixed delay's ensembled
play visits; a label kept every chunk's length at most) collects DAgger data: every seed's scripted demonstration is
recorded first (no frames), and each observation the policy is sent is kept with the
demonstration's answer for that state (`sim.commands.NearestTickExpert`: the motion from the
demonstrated tick nearest the measured joints, replayed from where the arm is and coming
back to the path over `--return-ticks` ticks, at most `--max-return` rad a chunk) as its label, one episode file per seed in
`vla.episodes`' layout (frames at the chunk starts; `/action` holds each chunk's label in
the rows the chunk covers). With `--expert-mix BETA` a chunk is the expert's own with
probability BETA (seeded per episode) instead of the policy's, as DAgger's first rounds mix.
In real time one observation is in flight; it leaves on the tick its answer lands (`--send
after-poll`, the default: the arrived chunk is taken before the tick's observation leaves),
as a robot that publishes as soon as its answer is in would, or on the tick after
(`next-tick`, every real-time row before 2026-12-25; one tick more of every chunk's delay).
`--render-samples 0` renders the camera without antialiasing: 30 against 70 ms a frame here,
which in real time is 2 ticks less of every chunk's delay; the policy's answers on the same
states rendered both ways agree to 98.9 % of tokens (`sim/render_pairs.py`, `vla.agree_renders`).
`--ensemble M` plays the chunks by temporal ensembling (`client.chunk_player.EnsemblePlayer`,
ACT's weights `exp(-M·i)` over every received chunk that covers a tick) instead of switching
to the newest; with `--sync`, `--replan-every K` sets how often it asks (ACT asks every tick).
`--video FILE.mp4` writes the
first episode as the robot saw it: each observation's frame held until the next one, at
the control rate (no extra renders, so real-time runs keep their timing).

`--sync --delay D` holds the chunk delay fixed instead, and deterministic: the simulation
pauses while the daemon answers, then runs D more ticks on what was already playing before
the chunk is entered at its step D, and the next observation is sent as the chunk lands (one
in flight, as in real time): real time's execution with the host's timing taken out.

usage: MUJOCO_GL=egl python tools/sim/closed_loop.py [--task transfer_cube|insertion] [--prefix m2tok] [--episodes 2]
       [--steps 200] [--instruction TEXT] [--seed 0 | --seeds S1,S2,...] [--sync] [--json OUT.json]
       [--torch MODEL_DIR] [--record FILE.npz] [--record-every 10] [--record-ticks]
       [--video FILE.mp4] [--render-samples N] [--dagger DIR [--expert-mix BETA]] [--ensemble M]
       [--send after-poll|next-tick]
"""
import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR, DT
import gym_aloha.tasks.sim as joint_sim
from gym_aloha import utils
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from client.chunk_player import EnsemblePlayer, SwitchPlayer  # noqa: E402
from client.m2tok_client import connect  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from aloha_demos import fast_task  # noqa: E402
from commands import NearestTickExpert  # noqa: E402

# Joint ranges of the ViperX arms in the scene (rad; grippers normalised 0..1): the robot
# side clips what it is sent, as a driver would.
LOW = np.array([-3.14, -1.85, -1.76, -3.14, -1.87, -3.14, 0.0] * 2)
HIGH = np.array([3.14, 1.26, 1.61, 3.14, 2.23, 3.14, 1.0] * 2)
STAGES = ["preprocess", "vision", "projector", "prefill", "decode", "m2tok", "total"]
TOOLS = Path(__file__).resolve().parent.parent
SPEC_CHUNK = 8  # SPEC's M²Tok chunk length; a model's own comes with each chunk (ChunkMsg.steps)


class TorchChunk:
    """What `vla.policy_pipe` answers, shaped as the client's chunk (the fields the loop reads)."""

    def __init__(self, actions, ids, t_ns, dt_ns):
        self.actions, self.ids, self.error = actions, ids, 0
        self.obs_capture_ns, self.published_ns = t_ns, t_ns + dt_ns
        self.steps = len(actions)
        # The pipe times only the whole step: the total, in the daemon's stage slots (µs).
        self.stage_us = [0.0] * (len(STAGES) - 1) + [dt_ns / 1e3]

    def chunk(self):
        return self.actions


class TorchPolicy:
    """The PyTorch reference policy behind `send_observation`/`wait_chunk`, synchronously."""

    def __init__(self, model_dir, instruction, n_ids, chunk_len):
        self.n_ids, self.k = n_ids, chunk_len
        self.p = subprocess.Popen([str(TOOLS.parent / ".venv/bin/python"), "-m", "vla.policy_pipe",
                                   str(Path(model_dir).resolve()), "--instruction", instruction,
                                   "--text-bin", str(TOOLS.parent / "target/release/m2tok-text")],
                                  cwd=TOOLS, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.seq, self.answer = 0, None

    def send_observation(self, frame, qpos, _instruction):
        t0 = time.monotonic_ns()
        self.p.stdin.write(np.ascontiguousarray(frame, np.uint8).tobytes())
        self.p.stdin.write(np.ascontiguousarray(qpos, "<f4").tobytes())
        self.p.stdin.flush()
        want = self.k * 14 * 4 + self.n_ids * 4
        buf = self.p.stdout.read(want)
        if len(buf) != want:
            raise RuntimeError(f"vla.policy_pipe stopped (exit {self.p.poll()})")
        actions = np.frombuffer(buf[:self.k * 56], "<f4").reshape(self.k, 14)
        ids = np.frombuffer(buf[self.k * 56:], "<i4")
        self.seq += 1
        self.answer = TorchChunk(actions, ids, t0, time.monotonic_ns() - t0)
        return self.seq

    def wait_chunk(self, _seq, timeout=None):
        return self.answer

    def close(self):
        self.p.stdin.close()
        self.p.wait()



def write_video(path, ticks, frames, steps, fps=50):
    """Frames shown at `ticks` (each held until the next), as an mp4 at the control rate."""
    import imageio.v2 as imageio
    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=8) as w:
        j = 0
        for t in range(steps):
            while j + 1 < len(ticks) and ticks[j + 1] <= t:
                j += 1
            w.append_data(frames[j])


# Per task: the joint-space scene, its task class, the objects' seeded start pose (the pose
# aloha_demos.py's demonstration of the same seed starts from) and the default instruction.
TASKS = {
    "transfer_cube": ("bimanual_viperx_transfer_cube.xml", fast_task(TransferCubeTask), utils.sample_box_pose,
                      "transfer the cube to the other arm"),
    "insertion": ("bimanual_viperx_insertion.xml", fast_task(InsertionTask),
                  lambda seed: np.concatenate(utils.sample_insertion_pose(seed)), "insert the peg into the socket"),
}


def make_env(seed, render_samples=None, task="transfer_cube"):
    """The joint-space scene of `task` for `seed`; `render_samples` sets the top camera's
    offscreen multisamples (None: the scene's 4, as the demonstrations were rendered)."""
    xml, task_class, pose, _ = TASKS[task]
    joint_sim.BOX_POSE[0] = pose(seed)  # the objects' pose for this episode
    physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / xml))
    physics.model.vis.quality.shadowsize = 0  # rendering is the slow part: no shadows
    if render_samples is not None:
        physics.model.vis.quality.offsamples = render_samples
    task = task_class(random=seed)
    return control.Environment(physics, task, time_limit=float("inf"), control_timestep=DT,
                               n_sub_steps=None, flat_observation=False), physics


class ScriptFails(Exception):
    """A seed whose scripted demonstration does not solve the task: no expert for it."""


class DaggerEpisode:
    """One seed's DAgger data: the scripted demonstration of the seed as the expert, the
    observations the policy was sent and the expert's chunk for each as its label."""

    def __init__(self, seed, steps, expert_mix, return_ticks, max_return, chunk_len, task="transfer_cube"):
        from aloha_demos import record  # the end-effector script: only this mode needs it
        demo = record(task, seed)
        self.task = task
        if demo["final_reward"] != 4:
            raise ScriptFails(f"the scripted demonstration of seed {seed} fails (its labels would teach the failure)")
        self.chunk_len = chunk_len
        self.seed, self.expert = seed, NearestTickExpert(demo["action"], demo["qpos"], chunk_len,
                                                          return_ticks=return_ticks, max_return=max_return)
        self.action = np.zeros((steps, 14), np.float32)
        self.qpos = np.zeros((steps, 14), np.float32)
        self.frames, self.ticks = [], []
        self.rng, self.mix = np.random.default_rng(20_000 + seed), expert_mix

    def label(self, tick, frame, qpos):
        """The expert's absolute chunk for this observation; kept with it unless the rows of
        the last kept label still cover this tick."""
        _, chunk = self.expert(qpos)
        # One /action row per tick holds one label, so observations closer together than a
        # chunk (a re-plan after a failed answer; --delay D < chunk_len) keep the first one's:
        # a label every chunk_len ticks at most, never one overwritten by the next.
        n = min(self.chunk_len, len(self.action) - tick)
        if n == self.chunk_len and not (self.ticks and self.ticks[-1] + self.chunk_len > tick):
            self.action[tick:tick + n] = chunk[:n]
            self.ticks.append(tick)
            self.frames.append(np.asarray(frame, np.uint8).copy())
        return np.asarray(chunk, np.float32)

    def expert_plays(self):
        return self.mix > 0 and self.rng.random() < self.mix

    def measured(self, tick, qpos):
        self.qpos[tick] = qpos

    def write(self, out, instruction, success):
        """Writes the episode file; returns its number of labelled observations."""
        from vla.episodes import write_episode
        out.mkdir(parents=True, exist_ok=True)
        # Rows no chunk covered (none in a whole sync episode) hold the measured joints.
        covered = np.zeros(len(self.action), bool)
        for t in self.ticks:
            covered[t:t + self.chunk_len] = True
        self.action[~covered] = self.qpos[~covered]
        write_episode(out / f"dagger_{self.seed:04d}.hdf5", self.action, self.qpos, np.stack(self.frames),
                      self.ticks, instruction, success=success, task=self.task, seed=self.seed)
        return len(self.ticks)


TASK_MAX_REWARD = 4  # both tasks' last stage


def episode_outcome(final_reward, best_reward):
    """An episode's two success criteria from its final and highest reward: `success`, the
    task's last stage still held at the final tick (this project's, the stricter), and
    `reached_max`, the last stage reached at any tick — ACT's (`imitate_episodes.py`: the
    episode's highest reward equals the environment's maximum; its paper's success rates) and
    gym-aloha's (`env.step` ends the episode as a success at the first tick of reward 4)."""
    return {"success": bool(final_reward == TASK_MAX_REWARD), "reached_max": bool(best_reward == TASK_MAX_REWARD)}


def solved_line(results, seeds):
    """The summary's count line, both criteria (`episode_outcome`); it starts with "solved" for
    the scripts that grep it. `seeds`: the first seed of a run of them, or the list run."""
    final = sum(r["success"] for r in results)
    reached = sum(r["reached_max"] for r in results)
    consecutive = isinstance(seeds, int) or list(seeds) == list(range(seeds[0], seeds[0] + len(seeds)))
    which = f"seeds from {seeds if isinstance(seeds, int) else seeds[0]}" if consecutive else \
        f"seeds {','.join(map(str, seeds))}"
    return (f"solved {final} of {len(results)} episodes ({which}; reward 4 at the final tick); "
            f"reward 4 reached in {reached} of {len(results)} (ACT's criterion)")


def pct(v, q):
    return float(np.percentile(v, q)) if len(v) else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--prefix", default="m2tok")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--task", choices=sorted(TASKS), default="transfer_cube")
    ap.add_argument("--instruction", default=None, help="default: the task's (as its demonstrations have it)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", default=None, metavar="S1,S2,...",
                    help="these seeds, one episode each, instead of --episodes from --seed")
    ap.add_argument("--connect-timeout", type=float, default=60)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--sync", action="store_true", help="pause the simulation while the daemon answers")
    ap.add_argument("--torch", type=Path, default=None, help="drive with the PyTorch reference policy (synchronous)")
    ap.add_argument("--record", type=Path, default=None, help="keep observations for offline token agreement")
    ap.add_argument("--record-every", type=int, default=10)
    ap.add_argument("--record-ticks", action="store_true",
                    help="with --sync and --record: every control tick's observation, not only those sent")
    ap.add_argument("--video", type=Path, default=None, help="the first episode as an mp4")
    ap.add_argument("--render-samples", type=int, default=None, metavar="N",
                    help="offscreen multisamples of the camera (default the scene's 4; 0 renders in "
                         "less than half the time, sim/render_pairs.py + vla.agree_renders measure the change)")
    ap.add_argument("--dagger", type=Path, default=None,
                    help="with --sync: keep each observation sent, labelled by the scripted expert")
    ap.add_argument("--expert-mix", type=float, default=0.0, metavar="BETA",
                    help="with --dagger: the fraction of chunks the expert plays instead of the policy")
    ap.add_argument("--replan-every", type=int, default=0, metavar="TICKS",
                    help="with --sync: ask for a new chunk after this many of a chunk's steps (0: the whole chunk)")
    ap.add_argument("--delay", type=int, default=0, metavar="TICKS",
                    help="with --sync: each chunk lands this many ticks after its observation (entered at its step "
                         "TICKS; the next observation leaves as it lands), a fixed and deterministic chunk delay")
    ap.add_argument("--ensemble", type=float, default=None, metavar="M",
                    help="temporal ensembling of overlapping chunks (ACT's weights exp(-M·i), i = 0 the oldest "
                         "prediction of a tick) instead of switching to each new chunk; with --sync, pair it with "
                         "--replan-every (ACT asks every tick)")
    ap.add_argument("--send", choices=["next-tick", "after-poll"], default="after-poll",
                    help="real time: when the next observation leaves once a chunk has landed: on the same tick "
                         "(after-poll, the default: the arrived chunk is taken first) or on the tick after "
                         "(next-tick, every real-time row before 2026-12-25)")
    ap.add_argument("--hold", choices=["measured", "last"], default="measured",
                    help="real time: what a tick no chunk covers commands: the measured joints (default) or "
                         "the last target sent (as m2tokd's CAN loop and the Piper hold)")
    ap.add_argument("--chunk-len", type=int, default=SPEC_CHUNK,
                    help="with --dagger: the expert's chunk length, the served model's (--torch: read from it)")
    ap.add_argument("--return-ticks", type=int, default=16,
                    help="with --dagger: the expert's way back to the path takes this many ticks")
    ap.add_argument("--max-return", type=float, default=0.15,
                    help="with --dagger: ... and at most this many rad per joint over a chunk")
    a = ap.parse_args()
    try:
        seeds = [int(v) for v in a.seeds.split(",")] if a.seeds else list(range(a.seed, a.seed + a.episodes))
    except ValueError:
        sys.exit(f"closed_loop: --seeds takes comma-separated integers, not {a.seeds!r}")
    if not seeds:
        sys.exit("closed_loop: no episodes to run")
    if a.instruction is None:
        a.instruction = TASKS[a.task][3]
    if a.delay and (not a.sync or a.replan_every or a.delay < 0):
        sys.exit("closed_loop: --delay needs --sync, and sets the re-planning itself (no --replan-every)")
    if a.torch is not None:
        meta = json.loads((a.torch / "vla.json").read_text())["m2tok"]
        steps = meta["chunk_len"] // 2 ** meta["down_blocks"]
        a.chunk_len = meta["chunk_len"]
        client = TorchPolicy(a.torch, a.instruction, 2 * steps * meta["quant_heads"], a.chunk_len)
        a.sync = True
    else:
        client = connect(a.prefix, a.connect_timeout)
    recorded = {"frame": [], "qpos": [], "episode": [], "tick": []}
    sent = 0
    video = ([], [])

    if a.record_ticks and not (a.sync and a.record is not None):
        sys.exit("closed_loop: --record-ticks needs --sync and --record")
    if a.dagger is not None and not a.sync:
        sys.exit("closed_loop: --dagger needs --sync (labels are for the states the chunks start at)")

    def keep(ep, tick, frame, qpos):
        for k, v in (("frame", frame), ("qpos", qpos), ("episode", seeds[ep]), ("tick", tick)):
            recorded[k].append(np.array(v))

    def observed(ep, tick, frame, qpos):
        nonlocal sent
        if a.record is not None and not a.record_ticks and sent % a.record_every == 0:
            keep(ep, tick, frame, qpos)
        sent += 1
        if a.video is not None and ep == 0:
            video[0].append(tick)
            video[1].append(frame[::2, ::2].copy())  # 320×240 keeps the file small
    period = DT  # 50 Hz
    results = []
    latency_ms, ipc_in_us, ipc_out_us, stage = [], [], [], {s: [] for s in STAGES}
    delays = []  # ticks from an observation's send to its chunk's arrival (real time)
    for ep, seed in enumerate(seeds):
        try:
            dagger = DaggerEpisode(seed, a.steps, a.expert_mix, a.return_ticks, a.max_return, a.chunk_len,
                                   a.task) \
                if a.dagger is not None else None
        except ScriptFails as e:
            print(f"episode {ep}: skipped, {e}", flush=True)
            continue
        env, physics = make_env(seed, a.render_samples, a.task)
        ts = env.reset()
        qpos = np.asarray(ts.observation["qpos"], np.float32)
        playing, play_from, sent_tick = None, 0, {}
        last_action, held = None, 0
        player = SwitchPlayer() if a.ensemble is None else EnsemblePlayer(a.ensemble)
        chunks = misses = 0
        pending = None
        episode_delays = []  # real time: each answer's delay in ticks, in the order sent
        landing = None  # --delay: (chunk, its observation's tick, the tick it lands)
        t0 = time.monotonic()
        reward = best = 0
        render_s = []
        for tick in range(a.steps):
            if a.sync:
                if a.delay:
                    if landing is not None and tick == landing[2]:
                        playing, play_from = landing[0], landing[1]
                        player.offer(playing, play_from)
                        landing = None
                    replan = landing is None  # one observation in flight, sent as the last chunk lands
                else:
                    replan = playing is None or tick - play_from >= min(len(playing), a.replan_every or len(playing))
                if a.record_ticks:
                    frame = physics.render(height=480, width=640, camera_id="top")
                    keep(ep, tick, frame, qpos)
                if replan:
                    if not a.record_ticks:
                        frame = physics.render(height=480, width=640, camera_id="top")
                    observed(ep, tick, frame, qpos)
                    expert_chunk = dagger.label(tick, frame, qpos) if dagger is not None else None
                    if dagger is not None and dagger.expert_plays():
                        if a.delay:  # the expert's chunk lands as the policy's would
                            landing = (expert_chunk, tick, tick + a.delay)
                        else:
                            playing, play_from = expert_chunk, tick
                    else:
                        seq = client.send_observation(frame, qpos, a.instruction)
                        c = client.wait_chunk(seq, timeout=30)
                        chunks += 1
                        latency_ms.append((c.published_ns - c.obs_capture_ns) / 1e6)
                        for i, s in enumerate(STAGES):
                            stage[s].append(c.stage_us[i] / 1e3)
                        if a.delay:
                            if c.error == 0:
                                landing = (c.chunk(), tick, tick + a.delay)
                                delays.append(a.delay)
                            else:
                                misses += 1  # the old chunk plays on; the next tick asks again
                        elif c.error == 0:
                            playing, play_from = c.chunk(), tick
                        else:
                            playing, misses = None, misses + 1
                    if a.delay:
                        pass  # the chunk is offered when it lands
                    elif playing is not None:
                        player.offer(playing, play_from)
                    else:
                        player.clear()
                if dagger is not None:
                    dagger.measured(tick, qpos)
                target = player.at(tick)
                action = np.clip(target if target is not None else qpos, LOW, HIGH)
                ts = env.step(action)
                qpos = np.asarray(ts.observation["qpos"], np.float32)
                reward = ts.reward or 0
                best = max(best, reward)
                continue
            due = t0 + tick * period
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            # --send after-poll: a chunk that has arrived is taken before this tick's
            # observation leaves, so the next one goes out on the tick its answer lands.
            for phase in ("poll", "send") if a.send == "after-poll" else ("send", "poll"):
                if phase == "send" and pending is None:
                    tr = time.perf_counter()
                    frame = physics.render(height=480, width=640, camera_id="top")
                    render_s.append(time.perf_counter() - tr)
                    observed(ep, tick, frame, qpos)
                    pending = client.send_observation(frame, qpos, a.instruction)
                    sent_tick[pending] = tick
                if phase != "poll":
                    continue
                c = client.latest_chunk()
                if c is not None and c.obs_seq == pending:
                    pending = None
                    if c.error == 0:
                        recv = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
                        delay = tick - sent_tick[c.obs_seq]
                        delays.append(delay)
                        episode_delays.append(delay)
                        chunks += 1
                        latency_ms.append((c.published_ns - c.obs_capture_ns) / 1e6)
                        ipc_in_us.append((c.received_ns - c.obs_capture_ns) / 1e3)
                        ipc_out_us.append((recv - c.published_ns) / 1e3)
                        for i, s in enumerate(STAGES):
                            stage[s].append(c.stage_us[i] / 1e3)
                        if delay < c.steps:
                            playing, play_from = c.chunk(), tick - delay
                            player.offer(playing, play_from)
                        else:
                            misses += 1
                    else:
                        episode_delays.append(None)  # answered with an error: nothing plays
            target = player.at(tick)
            if target is not None:
                action = np.clip(target, LOW, HIGH)
            else:
                if playing is not None:
                    held += 1  # a tick between chunks (before the first one is not counted)
                    if tick - play_from == len(playing):
                        misses += 1  # ran out before the next chunk arrived
                # Hold: the measured joints, or (--hold last) the last target sent, as
                # m2tokd's CAN loop and the Piper do.
                action = last_action if a.hold == "last" and last_action is not None else np.clip(qpos, LOW, HIGH)
            last_action = action
            ts = env.step(action)
            qpos = np.asarray(ts.observation["qpos"], np.float32)
            reward = ts.reward or 0
            best = max(best, reward)
        wall = time.monotonic() - t0
        res = {"episode": ep, "seed": seed, **episode_outcome(reward, best), "final_reward": float(reward),
               "max_reward": float(best), "ticks": a.steps,
               "chunks": chunks, "misses": misses, "held_ticks": held, "wall_s": round(wall, 2),
               "render_ms_p50": round(1e3 * pct(render_s, 50), 1)}
        if not a.sync:
            res["chunk_delays"] = episode_delays
        results.append(res)
        if dagger is not None:
            res["dagger_samples"] = dagger.write(a.dagger, a.instruction, res["success"])
        print(f"episode {ep}: {'success' if res['success'] else 'no success'} (final reward {reward}, best {best}), "
              f"{a.steps} ticks in {wall:.1f} s, {chunks} chunks, {misses} deadline misses, {held} ticks held, "
              f"render {res['render_ms_p50']} ms", flush=True)
    summary = {
        "episodes": results,
        "observation_to_chunk_ms": {"p50": pct(latency_ms, 50), "p99": pct(latency_ms, 99)},
        "observation_to_chunk_ms_samples": [round(x, 3) for x in latency_ms],
        "ipc_in_us": {"p50": pct(ipc_in_us, 50), "p99": pct(ipc_in_us, 99)},
        "ipc_out_us": {"p50": pct(ipc_out_us, 50), "p99": pct(ipc_out_us, 99)},
        "stages_ms": {s: {"p50": pct(v, 50), "p99": pct(v, 99)} for s, v in stage.items()},
        # Real time only: chunks by how many ticks after their observation they arrived.
        "chunk_delay_ticks": {str(d): delays.count(d) for d in sorted(set(delays))},
        "playback": "switch" if a.ensemble is None else f"ensemble {a.ensemble}",
    }
    health = client.health() if a.torch is None else None
    if health is not None and health.steps:
        summary["decode"] = {"steps": health.steps, "passes_per_step": health.decode_passes / health.steps,
                             "drafted_tokens": health.drafted_tokens, "accepted_tokens": health.accepted_tokens}
    print("| stage | median ms | p99 ms |\n|---|---|---|")
    for s in STAGES:
        print(f"| {s} | {summary['stages_ms'][s]['p50']:.2f} | {summary['stages_ms'][s]['p99']:.2f} |")
    print(f"observation → chunk: p50 {summary['observation_to_chunk_ms']['p50']:.2f} ms, "
          f"p99 {summary['observation_to_chunk_ms']['p99']:.2f} ms; IPC observation in p50 "
          f"{summary['ipc_in_us']['p50']:.0f} µs / p99 {summary['ipc_in_us']['p99']:.0f} µs, chunk out p50 "
          f"{summary['ipc_out_us']['p50']:.0f} µs / p99 {summary['ipc_out_us']['p99']:.0f} µs; "
          f"deadline misses {sum(r['misses'] for r in results)}")
    if delays:
        print(f"chunk delay (ticks from observation to chunk): {summary['chunk_delay_ticks']}")
    print(f"{solved_line(results, seeds)}; chunks played by {summary['playback']}")
    if "decode" in summary:
        d = summary["decode"]
        print(f"decoding: {d['passes_per_step']:.2f} LM passes per step over {d['steps']} steps; "
              f"{d['accepted_tokens']} of {d['drafted_tokens']} draft tokens accepted")
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1))
    if a.record is not None:
        np.savez_compressed(a.record, **{k: np.stack(v) for k, v in recorded.items()})
        print(f"recorded {len(recorded['tick'])} observations in {a.record}")
    if a.video is not None and video[0]:
        write_video(a.video, *video, a.steps)
        print(f"first episode written to {a.video}")
    if isinstance(client, TorchPolicy):
        client.close()


if __name__ == "__main__":
    main()
