#!/usr/bin/env python3
"""Observations recorded at every control tick (`sim/closed_loop.py --sync --record FILE
--record-ticks`) → the input folder of `m2tok-policy replay` as a robot whose chunks
arrive `--delay D` ticks after their observation would have sent them: in each episode
the observations of ticks 0, D, 2D, … (the next observation goes out when the previous
chunk arrives), so at each one D actions of the previous chunk are past. Replay it with
`--executed D` to measure speculative acceptance at that delay.

Writes frames.npy (u8 [N, H, W, 3]), qpos.npy (f32 [N, 14]) and text.npy (u32, the
instruction tokenized as the daemon tokenizes it).

usage: python -m vla.replay_dir REC.npz OUT_DIR --delay D --tokenizer tokenizer.json
       [--text-bin target/release/m2tok-text] [--instruction TEXT]
"""
import argparse
from pathlib import Path

import numpy as np

from vla.train import text_ids


def select(ticks, episodes, delay):
    """Indices of the observations at ticks 0, delay, 2·delay, … of every episode, in order."""
    if delay < 1:
        raise SystemExit(f"replay_dir: --delay must be at least 1 tick, not {delay}")
    keep = []
    for ep in dict.fromkeys(episodes.tolist()):
        idx = np.flatnonzero(episodes == ep)
        t = ticks[idx]
        if np.any(np.diff(t) != 1) or t[0] != 0:
            raise SystemExit(f"replay_dir: episode {ep} is not recorded at every tick from 0 "
                             "(record with --sync --record-ticks)")
        keep.extend(idx[t % delay == 0].tolist())
    return np.array(keep, np.int64)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rec", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--delay", type=int, required=True, help="ticks from an observation to its chunk")
    ap.add_argument("--tokenizer", type=Path, required=True, help="the model's tokenizer.json")
    ap.add_argument("--text-bin", type=Path, default=Path(__file__).resolve().parents[2] / "target/release/m2tok-text")
    ap.add_argument("--instruction", default="transfer the cube to the other arm")
    a = ap.parse_args()
    r = np.load(a.rec)
    for k in ("frame", "qpos", "episode", "tick"):
        if k not in r.files:
            raise SystemExit(f"replay_dir: {a.rec} has no '{k}' array")
    keep = select(r["tick"], r["episode"], a.delay)
    a.out.mkdir(parents=True, exist_ok=True)
    np.save(a.out / "frames.npy", np.ascontiguousarray(r["frame"][keep], np.uint8))
    np.save(a.out / "qpos.npy", np.ascontiguousarray(r["qpos"][keep], np.float32))
    np.save(a.out / "text.npy", np.array(text_ids(a.tokenizer, a.text_bin)(a.instruction), np.uint32))
    print(f"{len(keep)} observations every {a.delay} ticks in {a.out}")


if __name__ == "__main__":
    main()
