#!/usr/bin/env python3
"""sim/closed_loop.py's task and delay options (in .venv-sim, with m2tokd built): each task's
scene starts every seed from the objects its scripted demonstration (aloha_demos.py) starts
from; `--task insertion` through the daemon sends the Insertion scene's camera; `--sync
--delay D` sends one observation every D ticks (each as the previous chunk lands) with every
chunk's delay D; `--dagger` at `--delay 2` labels an observation every chunk's length with
the scripted expert's chunk for its joints; `--delay` without `--sync` is refused; an episode that reaches the task's last
stage and loses it counts under ACT's criterion and not as solved at the final tick, and the
summary line and JSON say both; `--seeds` runs the seeds listed, each its own scene.

usage: MUJOCO_GL=egl .venv-sim/bin/python tools/sim/test_closed_loop.py MODEL.gguf OUT_DIR
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import aloha_demos  # noqa: E402
import closed_loop  # noqa: E402

SEED = 5100  # never a training or evaluation seed


def start_frame(task, seed):
    env, physics = closed_loop.make_env(seed, None, task)
    ts = env.reset()
    return ts.observation["env_state"].copy(), physics.render(height=480, width=640, camera_id="top")


def dagger_at_delay(model, out, check):
    """`--dagger` at `--delay 2`: an observation every 2 ticks, a label kept every chunk's
    length (8), each the scripted expert's chunk for the joints of its observation."""
    import h5py
    from commands import NearestTickExpert
    steps, delay, chunk = 40, 2, 8
    rec, ddir = out / "dagger.npz", out / "dagger"
    run = subprocess.run([str(HERE.parent / "serve_closed_loop.sh"), str(model), str(out / "dagger.log"),
                          "--episodes", "1", "--seed", str(SEED), "--steps", str(steps), "--sync", "--delay", str(delay),
                          "--ensemble", "0.01", "--dagger", str(ddir), "--expert-mix", "0.5", "--chunk-len", str(chunk),
                          "--record", str(rec), "--record-every", "1"], capture_output=True, text=True)
    check("DAgger at a fixed delay completes", run.returncode == 0, (run.stdout + run.stderr)[-2000:])
    if run.returncode != 0:
        return
    r = np.load(rec)
    with h5py.File(ddir / f"dagger_{SEED:04d}.hdf5") as f:
        labelled, action = f["observations/images/steps"][()].tolist(), f["action"][()]
    check("DAgger at --delay 2: observations every 2 ticks", r["tick"].tolist() == list(range(0, steps, delay)),
          f"(ticks {r['tick'].tolist()})")
    check("DAgger at --delay 2: a label every 8 ticks, none overwritten", labelled == list(range(0, steps - chunk + 1, chunk)),
          f"(labelled ticks {labelled})")
    demo = aloha_demos.record("transfer_cube", SEED)
    expert = NearestTickExpert(demo["action"], demo["qpos"], chunk, return_ticks=16, max_return=0.15)
    want = {}
    for tick, qpos in zip(r["tick"].tolist(), r["qpos"]):
        _, c = expert(qpos)
        want[tick] = np.asarray(c, np.float32)
    err = max(float(np.abs(action[t:t + chunk] - want[t]).max()) for t in labelled)
    check("each label is the expert's chunk for its observation's joints", err < 1e-5, f"(largest difference {err:.2e})")


def seed_list(model, out, frame, check):
    """`--seeds`: one episode per listed seed, in the order listed, each scene that seed's
    (the first frame sent is its start render) and each episode's JSON naming its seed."""
    seeds = [SEED + 1, SEED]
    rec, js = out / "seeds.npz", out / "seeds.json"
    run = subprocess.run([str(HERE.parent / "serve_closed_loop.sh"), str(model), str(out / "seeds.log"),
                          "--seeds", ",".join(map(str, seeds)), "--steps", "6", "--sync", "--delay", "3",
                          "--record", str(rec), "--record-every", "1", "--json", str(js)],
                         capture_output=True, text=True)
    check("--seeds: a run over a seed list completes", run.returncode == 0, run.stderr[-2000:])
    if run.returncode != 0:
        return
    r, summary = np.load(rec), json.loads(js.read_text())
    check("--seeds: one episode per seed, in the order listed, each naming its seed",
          [e["seed"] for e in summary["episodes"]] == seeds and r["episode"].tolist() == [s for s in seeds for _ in (0, 3)],
          f"({[e.get('seed') for e in summary['episodes']]}, recorded {r['episode'].tolist()})")
    second = r["frame"][r["episode"].tolist().index(SEED)]
    check("--seeds: each episode's scene is its seed's", np.array_equal(second, frame),
          f"(mean difference {np.abs(second.astype(int) - frame).mean():.3f})")
    check("--seeds: the summary line lists the seeds", f"seeds {SEED + 1},{SEED};" in run.stdout, run.stdout[-300:])
    bad = subprocess.run([sys.executable, str(HERE / "closed_loop.py"), "--seeds", "1,x"], capture_output=True, text=True)
    check("--seeds with a non-integer is refused with a message", bad.returncode != 0 and "--seeds takes" in bad.stderr,
          bad.stderr[-300:])


def send_order(model, out, check):
    """Real time, one observation in flight: the next one leaves on the tick after its answer
    lands (next-tick) or on that tick (after-poll, also what a run without --send does); the
    recorded send ticks show which. 150 ticks (3 s) give the check its five answers even where
    a shared core makes a step 200 ms (60 ticks gave three there)."""
    for send, extra in (("next-tick", 1), ("after-poll", 0), ("default", 0)):
        rec, js = out / f"send-{send}.npz", out / f"send-{send}.json"
        flag = [] if send == "default" else ["--send", send]
        run = subprocess.run([str(HERE.parent / "serve_closed_loop.sh"), str(model), str(out / f"send-{send}.log"),
                              "--episodes", "1", "--seed", str(SEED), "--steps", "150", *flag,
                              "--record", str(rec), "--record-every", "1", "--json", str(js)],
                             capture_output=True, text=True)
        check(f"--send {send}: a real-time run completes", run.returncode == 0, run.stderr[-2000:])
        if run.returncode != 0:
            continue
        ticks = np.load(rec)["tick"].tolist()
        delays = json.loads(js.read_text())["episodes"][0]["chunk_delays"]
        # An answer that is an error carries no delay (None); the gap after it is not checked.
        gaps = [(b - a, d) for a, b, d in zip(ticks, ticks[1:], delays) if d is not None]
        check(f"--send {send}: each observation leaves {extra} tick(s) after the answer before it lands",
              len(gaps) >= 5 and all(g == d + extra for g, d in gaps), f"(send ticks {ticks}, delays {delays})")


def main():
    model, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    passed, failed = 0, 0

    def check(name, ok, detail=""):
        nonlocal passed, failed
        passed, failed = passed + bool(ok), failed + (not ok)
        print(f"{'ok' if ok else 'FAILED'}: {name} {detail}")

    frames = {}
    for task in ("transfer_cube", "insertion"):
        objects, frames[task] = start_frame(task, SEED)
        demo_objects = aloha_demos.script_commands(task, SEED)[1]
        check(f"{task}: the closed loop's scene starts from the demonstration's objects",
              objects.shape == demo_objects.shape and np.allclose(objects, demo_objects, atol=1e-6),
              f"(largest difference {np.abs(objects - demo_objects).max() if objects.shape == demo_objects.shape else objects.shape})")

    # Reward 4 reached, then the cube dropped (final reward 2): ACT's success, not ours.
    dropped, held, never = (closed_loop.episode_outcome(f, b) for f, b in ((2, 4), (4, 4), (3, 3)))
    check("a last stage reached and lost: reached_max, not success", dropped == {"success": False, "reached_max": True},
          f"({dropped})")
    check("a last stage held to the final tick: both", held == {"success": True, "reached_max": True}, f"({held})")
    check("a last stage never reached: neither", never == {"success": False, "reached_max": False}, f"({never})")
    line = closed_loop.solved_line([dropped, held, never], 1000)
    check("the solved line counts both criteria", line.startswith("solved 1 of 3 ") and "reward 4 reached in 2 of 3" in line,
          f"({line})")

    steps, delay = 40, 3
    rec, js = out / "insertion.npz", out / "insertion.json"
    run = subprocess.run([str(HERE.parent / "serve_closed_loop.sh"), str(model), str(out / "insertion.log"),
                          "--task", "insertion", "--episodes", "1", "--seed", str(SEED), "--steps", str(steps),
                          "--sync", "--delay", str(delay), "--record", str(rec), "--record-every", "1",
                          "--json", str(js)], capture_output=True, text=True)
    check("a synchronous run at a fixed delay completes", run.returncode == 0, run.stderr[-2000:])
    if run.returncode == 0:
        r, summary = np.load(rec), json.loads(js.read_text())
        sent = list(range(0, steps, delay))
        check("--delay 3: an observation every 3 ticks, each sent as the previous chunk lands",
              r["tick"].tolist() == sent, f"(ticks {r['tick'].tolist()})")
        check("--delay 3: every chunk's delay is 3 ticks", summary["chunk_delay_ticks"] == {str(delay): len(sent)},
              f"({summary['chunk_delay_ticks']})")
        ep = summary["episodes"][0]
        check("the JSON's episode carries both criteria, from its rewards",
              ep["reached_max"] == (ep["max_reward"] == 4) and ep["success"] == (ep["final_reward"] == 4),
              f"({ep})")
        check("the run's summary line says both criteria", "reward 4 reached in" in run.stdout, run.stdout[-300:])
        first = r["frame"][0]
        check("--task insertion: the daemon is sent the Insertion scene's camera",
              np.array_equal(first, frames["insertion"]) and not np.array_equal(first, frames["transfer_cube"]),
              f"(mean difference to the Insertion render {np.abs(first.astype(int) - frames['insertion']).mean():.3f})")
    dagger_at_delay(model, out, check)
    seed_list(model, out, frames["transfer_cube"], check)
    send_order(model, out, check)
    bad = subprocess.run([sys.executable, str(HERE / "closed_loop.py"), "--delay", "2"], capture_output=True, text=True)
    check("--delay without --sync is refused with a message", bad.returncode != 0 and "--delay needs --sync" in bad.stderr,
          bad.stderr[-300:])
    print(f"test_closed_loop: {passed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
