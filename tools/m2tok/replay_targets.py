#!/usr/bin/env python3
"""The chunks a policy would have to output to replay demonstrations, for
`sim/replay_chunks.py`: per episode and every k-th step, the commanded chunk as in-chunk
deltas (`a[t+i] − a[t]`), as deltas to the measured joints (`a[t+i] − qpos[t]`), and the
latter through a trained M²Tok (encode, then decode) when one is given (an absolute
tokenizer encodes the commands `a[t+i]` themselves: `tokenizer_frame`); plus the episode's
absolute commands and measured joints (keys `action` and `qpos`, not chunk rows), from which
the replay recomputes each chunk at the joints it measures.

usage: python -m m2tok.replay_targets OUT_DIR EPISODE.hdf5 [...] [--m2tok DIR] [--k 8]
(DIR holds m2tok.safetensors and the vla.json or model.json naming its config)
"""
import argparse
import json
from pathlib import Path

import h5py
import numpy as np
import torch
from safetensors.torch import load_file

from m2tok.frame import tokenizer_frame
from m2tok.model import M2Tok, M2TokConfig


def load_tokenizer(d):
    d = Path(d)
    if (d / "model.json").exists():
        cfg = json.loads((d / "model.json").read_text())["config"]
    else:
        cfg = json.loads((d / "vla.json").read_text())["m2tok"]
    m = M2Tok(M2TokConfig(**cfg))
    m.load_state_dict(load_file(d / "m2tok.safetensors"))
    return m.eval()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("episodes", nargs="+", type=Path)
    ap.add_argument("--m2tok", type=Path)
    ap.add_argument("--k", type=int, default=8)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    tok = load_tokenizer(a.m2tok) if a.m2tok else None
    frame = tokenizer_frame(a.m2tok) if a.m2tok else None
    for p in a.episodes:
        with h5py.File(p) as f:
            act = np.asarray(f["action"], np.float32)
            q = np.asarray(f["observations/qpos"], np.float32)
            seed = int(f.attrs["seed"])
        starts = range(0, len(act) - a.k + 1, a.k)
        out = {"action": act, "qpos": q, "in_chunk": np.stack([act[t:t + a.k] - act[t] for t in starts]),
               "to_qpos": np.stack([act[t:t + a.k] - q[t] for t in starts])}
        if tok is not None:
            # An absolute tokenizer encodes the commands themselves; its reconstruction is
            # stored, as every row, relative to the measured joints at the chunk's start.
            base = np.stack([q[t] for t in starts])[:, None] if frame == "absolute" else 0
            x = torch.from_numpy(out["to_qpos"] + base)
            n = len(x)
            with torch.no_grad():
                r = tok.decode(tok.encode(torch.cat([x[..., :7], x[..., 7:]], 0)))
            out["tokenized"] = torch.cat([r[:n], r[n:]], -1).numpy() - base
            err = float(np.sqrt(((out["tokenized"] - out["to_qpos"]) ** 2).mean()))
            print(f"{p.name}: reconstruction RMS {err:.4f}")
        np.savez(a.out / f"{seed}.npz", **out)


if __name__ == "__main__":
    main()
