#!/usr/bin/env python3
"""The trainer under torchrun with two CPU processes (gloo) gives the same loss curve as
one process on the same global batches.

usage: python -m m2tok.test_ddp WORKDIR
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def curve(path):
    return [json.loads(l)["loss"] for l in open(path / "log.jsonl")]


def main():
    work = Path(sys.argv[1])
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    chunks = np.cumsum(rng.normal(0, 0.05, size=(256, 8, 14)), axis=1).astype(np.float32)
    np.save(work / "chunks.npy", chunks)
    common = ["--data", str(work / "chunks.npy"), "--batch", "64", "--steps", "12", "--tiny", "--seed", "7",
              "--lr", "1e-3", "--threads", "1"]
    py = sys.executable
    subprocess.run([py, "-m", "m2tok.train", "--out", str(work / "one"), *common], check=True, capture_output=True)
    ddp = [py, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "m2tok.train", "--out", str(work / "two"), *common]
    for attempt in range(2):
        # One retry: the rendezvous can lose a race for its port on a busy machine.
        r = subprocess.run(ddp, capture_output=True, text=True)
        if r.returncode == 0:
            break
        print(f"torchrun attempt {attempt + 1} failed:\n{r.stderr[-2000:]}")
    else:
        raise SystemExit("test_ddp: 0 passed, 1 failed (torchrun did not complete)")
    one, two = np.array(curve(work / "one")), np.array(curve(work / "two"))
    worst = float(np.max(np.abs(one - two) / np.abs(one)))
    print(f"1 process: {np.round(one[[0, 5, -1]], 6)}  2 processes (DDP, gloo): {np.round(two[[0, 5, -1]], 6)}")
    print(f"max relative difference over {len(one)} steps: {worst:.2e}")
    ok = len(one) == len(two) == 12 and worst < 1e-4 and one[-1] < one[0]
    print(f"test_ddp: {int(ok)} passed, {int(not ok)} failed")
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
