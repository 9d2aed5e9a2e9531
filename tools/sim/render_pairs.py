#!/usr/bin/env python3
"""The same simulated states rendered two ways, for checking that a cheaper render does
not change what the policy sees: replays a seed's scripted demonstration in two identical
joint-space scenes (deterministic physics: the same states), one rendering the top camera
with the default 4 offscreen multisamples (what the demonstrations were rendered with),
the other with `--samples` (0: no antialiasing, about half the render time here), and
writes both as closed-loop records (`frame`, `qpos`, `episode`, `tick`) for
`vla.agree_renders`. Prints both render times (median ms).

usage: MUJOCO_GL=egl python tools/sim/render_pairs.py OUT_DIR [--seed 1000] [--every 20] [--samples 0]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from aloha_demos import record  # noqa: E402
from closed_loop import make_env  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--samples", type=int, default=0)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    recs = {"default": {k: [] for k in ("frame", "qpos", "episode", "tick")}, "cheap": None}
    recs["cheap"] = {k: [] for k in recs["default"]}
    times = {"default": [], "cheap": []}
    for seed in range(a.seed, a.seed + a.episodes):
        commands = record("transfer_cube", seed)["action"]
        scenes = {}
        for name in ("default", "cheap"):
            env, physics = make_env(seed, a.samples if name == "cheap" else None)
            scenes[name] = (env, physics, env.reset())
        for t, cmd in enumerate(commands):
            for name, (env, physics, ts) in scenes.items():
                if t % a.every == 0:
                    t0 = time.perf_counter()
                    frame = physics.render(height=480, width=640, camera_id="top")
                    times[name].append(time.perf_counter() - t0)
                    r = recs[name]
                    for k, v in (("frame", frame), ("qpos", ts.observation["qpos"]), ("episode", seed), ("tick", t)):
                        r[k].append(np.array(v))
                scenes[name] = (env, physics, env.step(cmd))
    for name, r in recs.items():
        np.savez_compressed(a.out / f"{name}.npz", **{k: np.stack(v) for k, v in r.items()})
    same_q = np.array_equal(np.stack(recs["default"]["qpos"]), np.stack(recs["cheap"]["qpos"]))
    diff = np.abs(np.stack(recs["default"]["frame"]).astype(int) - np.stack(recs["cheap"]["frame"]).astype(int))
    print(f"{len(times['default'])} states (same joints in both scenes: {same_q}); render median "
          f"{1e3 * np.median(times['default']):.1f} ms with 4 samples, {1e3 * np.median(times['cheap']):.1f} ms "
          f"with {a.samples}; pixel difference mean {diff.mean():.2f}, max {diff.max()} (of 255)")


if __name__ == "__main__":
    main()
