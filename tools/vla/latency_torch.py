#!/usr/bin/env python3
"""The same policy loop in PyTorch (transformers' Qwen2 with its KV cache, SigLIP,
projectors, M²Tok), timed per stage on this machine: the reference column of the latency
table (`tools/vla_latency.sh`).

usage: python -m vla.latency_torch CKPT_DIR --dtype f32|bf16 [--steps 3] [--threads 2] --out FILE.json
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from vla.reference import load_dir


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ckpt", type=Path)
    ap.add_argument("--dtype", choices=["f32", "bf16"], default="bf16")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dtype = torch.bfloat16 if a.dtype == "bf16" else torch.float32
    policy = load_dir(a.ckpt, dtype=dtype)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    qpos = rng.uniform(-1, 1, 14).astype(np.float32)
    text = rng.integers(0, 1000, 12).astype(np.uint32)
    policy.step(frame, qpos, text)  # warm-up
    steps = []
    for i in range(a.steps):
        steps.append(policy.step(frame, qpos, text)["times"])
        print(f"torch {a.dtype} step {i}: {steps[-1]['total']:.3f} s", flush=True)
    a.out.write_text(json.dumps({"dtype": a.dtype, "threads": a.threads, "steps": steps}))


if __name__ == "__main__":
    main()
