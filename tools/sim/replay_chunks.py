#!/usr/bin/env python3
"""Replays demonstrations chunk by chunk in the joint-space TransferCube (`--task insertion`:
Insertion) scene, each chunk
anchored at the joints measured when it starts — as the runtime's `qpos_now` anchor applies
a policy's chunks — and counts the episodes solved (reward 4 at the last step) per row.

Two kinds of row:
- **open loop**: the chunks `m2tok.replay_targets` stored (in-chunk deltas, deltas to the
  demonstration's measured joints, those through the tokenizer). Nothing corrects an error:
  a chunk that ends 5 mrad off moves every later chunk's start by as much, and the errors
  add up over the episode's 50 chunks.
- **re-targeted**: each chunk recomputed from the demonstration's absolute commands at the
  joints the replay measures (`a[t+i] − qpos_now`), exactly or through the tokenizer
  (`--m2tok`; an absolute tokenizer round-trips the joint targets `a[t+i]` themselves). That is what a policy that has learnt the demonstrations outputs — it sees
  the joints in its state tokens — so this row bounds what the tokenizer lets a policy
  reach; the open-loop rows bound only a policy blind to where the arm is.
- **re-planned**: each chunk taken from the demonstration at the tick whose measured joints
  are nearest the joints the replay measures (searched from the last chunk's tick up to 2k
  ticks ahead; the latest tick within 5 mrad of the nearest wins, so waits do not stall),
  re-targeted there, exactly or through the tokenizer. This is a policy that re-plans from
  the state it reached: a chunk that fell short is not caught up by the clock, as the
  re-targeted row does, but continued from where the arm is — the way a trained policy's
  errors compound, without its errors of choice.
`--noise SIGMA` adds rows with independent Gaussian noise (rad) on every step of every
chunk, open loop and re-targeted, on all joints, the arm joints only and the grippers only:
how precise a policy's output must be.

usage: MUJOCO_GL=egl python tools/sim/replay_chunks.py DIR [--m2tok TOKENIZER_DIR]
       [--noise SIGMA ...] [--k 8] [--task transfer_cube|insertion]     (DIR: replay_targets' output)
"""
import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from closed_loop import HIGH, LOW, make_env  # noqa: E402
from commands import NearestTickExpert  # noqa: E402

TOOLS = Path(__file__).resolve().parent.parent
GRIPPERS = np.zeros(14, bool)
GRIPPERS[[6, 13]] = True
MASKS = {"all joints": np.ones(14), "arm joints": (~GRIPPERS).astype(float),
         "grippers": GRIPPERS.astype(float)}


class PipeTokenizer:
    """`m2tok.roundtrip_pipe` in the main venv: chunks in, reconstructed chunks out."""

    def __init__(self, d, k):
        self.k = k
        sys.path.insert(0, str(TOOLS))
        from m2tok.frame import tokenizer_frame
        # An absolute tokenizer round-trips joint targets, so a chunk relative to q0 goes in
        # as q0 + chunk and comes back less q0: the rows below stay relative to q0.
        self.absolute = tokenizer_frame(d) == "absolute"
        self.p = subprocess.Popen([str(TOOLS.parent / ".venv/bin/python"), "-m", "m2tok.roundtrip_pipe",
                                   str(Path(d).resolve()), "--k", str(k)], cwd=TOOLS,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def __call__(self, chunk, q0):
        base = q0 if self.absolute else 0
        self.p.stdin.write(np.ascontiguousarray(chunk + base, "<f4").tobytes())
        self.p.stdin.flush()
        buf = self.p.stdout.read(self.k * 14 * 4)
        if len(buf) != self.k * 14 * 4:
            raise RuntimeError(f"m2tok.roundtrip_pipe stopped (exit {self.p.poll()})")
        return np.frombuffer(buf, "<f4").reshape(self.k, 14) - base

    def close(self):
        self.p.stdin.close()
        self.p.wait()


def replay(seed, next_chunk, n_chunks, task="transfer_cube"):
    """Plays `n_chunks` chunks, `next_chunk(i, qpos_now)` giving chunk i's deltas to the joints
    measured at its start → (solved: reward 4 at the last step, the best reward reached: 1
    touched, 2 lifted, 3 both grippers hold, 4 handed over)."""
    env, _ = make_env(seed, None, task)
    ts = env.reset()
    best = 0.0
    for i in range(n_chunks):
        q0 = np.asarray(ts.observation["qpos"], np.float32)
        for d in next_chunk(i, q0):
            ts = env.step(np.clip(q0 + d, LOW, HIGH))
            best = max(best, float(ts.reward or 0))
    return ts.reward == 4, best


def replan(act, qd, k):
    """`next_chunk` for the re-planned row: the demonstration as a `NearestTickExpert`,
    its chunk re-targeted at the joints measured."""
    expert = NearestTickExpert(act, qd, k)
    return lambda i, q0: expert(q0)[1] - q0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", type=Path)
    ap.add_argument("--m2tok", type=Path, help="a trained tokenizer: adds the re-targeted row through it")
    ap.add_argument("--noise", type=float, nargs="*", default=[])
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--task", choices=["transfer_cube", "insertion"], default="transfer_cube",
                    help="the scene the demonstrations were recorded in")
    a = ap.parse_args()
    files = sorted(a.dir.glob("*.npz"))
    if not files:
        sys.exit(f"replay_chunks: no .npz in {a.dir} (run m2tok.replay_targets first)")
    tok = PipeTokenizer(a.m2tok, a.k) if a.m2tok else None
    solved, stages = {}, {}

    def count(name, result):
        ok, best = result
        solved[name] = solved.get(name, 0) + int(ok)
        stages.setdefault(name, []).append(int(best))

    for f in files:
        z = np.load(f)
        seed, act, qd = int(f.stem), z["action"], z["qpos"]
        starts = range(0, len(act) - a.k + 1, a.k)
        rows = [x for x in z.files if x not in ("action", "qpos")]
        for name in rows:
            count(f"open loop: {name}", replay(seed, lambda i, q0, c=z[name]: c[i], len(starts), a.task))
        retarget = lambda i, q0: act[starts[i]:starts[i] + a.k] - q0  # noqa: E731
        count("re-targeted: exact", replay(seed, retarget, len(starts), a.task))
        count("re-planned: exact", replay(seed, replan(act, qd, a.k), len(starts), a.task))
        if tok is not None:
            count("re-targeted: through the tokenizer",
                  replay(seed, lambda i, q0: tok(retarget(i, q0), q0), len(starts), a.task))
            plan = replan(act, qd, a.k)
            count("re-planned: through the tokenizer", replay(seed, lambda i, q0: tok(plan(i, q0), q0), len(starts), a.task))
        for sigma in a.noise:
            for mname, mask in MASKS.items():
                rng = np.random.default_rng(seed)
                noisy = lambda c: c + rng.normal(0, sigma, c.shape) * mask  # noqa: E731
                count(f"open loop: to_qpos + noise {sigma} rad on {mname}",
                      replay(seed, lambda i, q0: noisy(act[starts[i]:starts[i] + a.k] - qd[starts[i]]), len(starts), a.task))
                count(f"re-targeted: exact + noise {sigma} rad on {mname}",
                      replay(seed, lambda i, q0: noisy(retarget(i, q0)), len(starts), a.task))
    if tok is not None:
        tok.close()
    for name, n in solved.items():
        # Where the unsolved replays stopped: the stage each one reached at best.
        lost = [b for b in stages[name] if b < 4]
        best = ", ".join(f"{sum(b == s for b in lost)} at stage {s}" for s in range(4) if s in lost)
        print(f"{name}: {n}/{len(files)} solved" + (f" (best stage of the others: {best})" if best else ""))


if __name__ == "__main__":
    main()
