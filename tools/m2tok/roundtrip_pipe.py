#!/usr/bin/env python3
"""A trained M²Tok as a filter on a pipe, for the simulator's venv (which has no torch):
reads bimanual chunks of `k × 14` little-endian float32 from stdin, one at a time, and
writes each one back through the tokenizer (encode, then decode) in the same layout.
Exits at end of input. `sim/replay_chunks.py --m2tok DIR` starts it.

usage: python -m m2tok.roundtrip_pipe DIR [--k 8]   (DIR as m2tok.replay_targets takes it)
"""
import argparse
import sys

import numpy as np
import torch

from m2tok.replay_targets import load_tokenizer


def requests(inp, size, partial):
    """Fixed-size requests from `inp` until its end; a truncated last one exits with
    `partial` and the byte counts (a pipe worker's protocol: no framing but the size)."""
    while True:
        buf = inp.read(size)
        if len(buf) < size:
            if buf:
                sys.exit(f"{partial} of {len(buf)} of {size} bytes at end of input")
            return
        yield buf


def roundtrip(tok, chunk):
    """One [k, 14] chunk through the tokenizer, each arm as its own sequence."""
    x = torch.from_numpy(chunk)[None]
    with torch.no_grad():
        r = tok.decode(tok.encode(torch.cat([x[..., :7], x[..., 7:]], 0)))
    return torch.cat([r[:1], r[1:]], -1)[0].numpy().astype("<f4")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("m2tok")
    ap.add_argument("--k", type=int, default=8)
    a = ap.parse_args()
    torch.set_num_threads(1)
    tok = load_tokenizer(a.m2tok)
    out = sys.stdout.buffer
    for buf in requests(sys.stdin.buffer, a.k * 14 * 4, "roundtrip_pipe: a partial chunk"):
        chunk = np.frombuffer(buf, "<f4").reshape(a.k, 14).copy()
        out.write(roundtrip(tok, chunk).tobytes())
        out.flush()


if __name__ == "__main__":
    main()
