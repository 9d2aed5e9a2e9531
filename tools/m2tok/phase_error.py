#!/usr/bin/env python3
"""A tokenizer's reconstruction error per phase of the episode, on demonstrations: every
chunk `a[t:t+k] − qpos[t]` (the runtime's qpos_now anchor) encoded and decoded, RMS over the
arm joints (rad) per `--phase`-tick window, beside the RMS of the chunk's within-chunk motion
(`a[t+k−1] − a[t]`) there. Fast motion — an episode's first ticks — is where a tokenizer that
keeps offsets but flattens velocity fails, and a policy that replans from the state it
reached never makes up what the first chunks lost (README, "Training a policy").

usage: python -m m2tok.phase_error TOKENIZER_DIR [TOKENIZER_DIR ...] --episodes E.hdf5 ...
       [--phase 40]
"""
import argparse
from pathlib import Path

import h5py
import numpy as np
import torch

from m2tok.frame import tokenizer_frame
from m2tok.replay_targets import load_tokenizer

ARM = list(range(6)) + list(range(7, 13))


def chunks(paths, k):
    """Every whole chunk of every episode: deltas [N, k, 14], their start ticks [N] and the
    joints measured there [N, 1, 14]."""
    out, ticks, at = [], [], []
    for p in paths:
        with h5py.File(p) as f:
            a, q = f["action"][:], f["observations/qpos"][:]
        for t in range(len(a) - k + 1):
            out.append(a[t:t + k] - q[t])
            ticks.append(t)
            at.append(q[t][None])
    return np.stack(out).astype(np.float32), np.array(ticks), np.stack(at).astype(np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tokenizers", type=Path, nargs="+")
    ap.add_argument("--episodes", type=Path, nargs="+", required=True)
    ap.add_argument("--phase", type=int, default=40)
    a = ap.parse_args()
    toks = [load_tokenizer(d) for d in a.tokenizers]
    k = toks[0].config.chunk_len
    x, ticks, starts = chunks(a.episodes, k)
    rec = []
    # An absolute tokenizer reconstructs the commands: its input is the chunk plus qpos[t],
    # and the error is the same in either frame.
    with torch.no_grad():
        for d, tok in zip(a.tokenizers, toks):
            base = starts if tokenizer_frame(d) == "absolute" else 0
            y = []
            for arm in (slice(0, 7), slice(7, 14)):
                xa = torch.from_numpy((x + base)[..., arm])
                y.append(torch.cat([tok.decode(tok.encode(xa[i:i + 1024])) for i in range(0, len(xa), 1024)]).numpy())
            rec.append(np.concatenate(y, -1) - base)
    motion = x[:, -1] - x[:, 0]
    names = " | ".join(str(d.name) for d in a.tokenizers)
    print(f"{len(x)} chunks from {len(a.episodes)} episodes; RMS over the arm joints, rad")
    print(f"| ticks | chunk motion | {names} |\n|---|---|" + "---|" * len(toks))
    for lo in range(0, int(ticks.max()) + 1, a.phase):
        s = (ticks >= lo) & (ticks < lo + a.phase)
        m = np.sqrt((motion[s][:, ARM] ** 2).mean())
        errs = " | ".join(f"{np.sqrt(((r[s][..., ARM] - x[s][..., ARM]) ** 2).mean()):.4f}" for r in rec)
        print(f"| {lo}–{lo + a.phase - 1} | {m:.4f} | {errs} |")


if __name__ == "__main__":
    main()
