#!/usr/bin/env python3
"""The PyTorch reference policy (`vla.reference`, transformers) as a worker on a pipe, for
the simulator's venv (which has no torch): `sim/closed_loop.py --torch DIR` starts it and
drives the simulated robot with it synchronously — the same observations, prompt and
greedy decoding as m2tokd, with no Rust and no shared memory in the way.

Protocol, little-endian, one request at a time: the frame (480 × 640 × 3 u8, row-major)
then the 14 joint positions (f32) in; the chunk (k × 14 f32, absolute joint targets:
`qpos + deltas`, as the daemon publishes) then the answer's ids (2 · latent steps · heads
i32, `head·codes + code`, left arm first) out. Exits at end of input.

usage: python -m vla.policy_pipe MODEL_DIR --text-bin BIN --instruction TEXT [--threads 2]
       (MODEL_DIR: vla.train's `model/`, or vla.make_tiny's output)
"""
import argparse
import sys

import numpy as np
import torch

from m2tok.roundtrip_pipe import requests
from vla.reference import load_dir
from vla.train import text_ids

FRAME_HW = (480, 640)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--text-bin", required=True, help="the runtime's m2tok-text, which tokenizes as m2tokd does")
    ap.add_argument("--instruction", required=True)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    ref = load_dir(a.model)
    from pathlib import Path
    words = text_ids(Path(a.model) / "tokenizer.json", a.text_bin)(a.instruction)
    frame_bytes = FRAME_HW[0] * FRAME_HW[1] * 3
    out = sys.stdout.buffer
    for buf in requests(sys.stdin.buffer, frame_bytes + 14 * 4, "policy_pipe: a partial request"):
        frame = np.frombuffer(buf[:frame_bytes], np.uint8).reshape(*FRAME_HW, 3)
        qpos = np.frombuffer(buf[frame_bytes:], "<f4").copy()
        if not np.isfinite(qpos).all():
            sys.exit("policy_pipe: a joint state with NaN or infinity")
        r = ref.step(frame, qpos, words)
        out.write(np.ascontiguousarray(r["chunk"], "<f4").tobytes())
        out.write(np.ascontiguousarray(r["action_ids"], "<i4").tobytes())
        out.flush()


if __name__ == "__main__":
    main()
