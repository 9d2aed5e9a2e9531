"""Drives a running m2tokd for a fixed time, as a robot would: one observation
(640×480 frame, 14 joints, a fixed instruction) as soon as the previous chunk is back.
Prints one JSON line: messages, error chunks, IPC in (capture → daemon receive) and out
(chunk written → this process woke), observation → chunk (capture → chunk written), and
the policy's per-stage times, p50/p99 in µs.

usage: python -m client.drive PREFIX SECONDS
"""
import json
import sys
import time

import numpy as np

from client.m2tok_client import connect


def main():
    prefix, seconds = sys.argv[1], float(sys.argv[2])
    client = connect(prefix)
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    qpos = rng.uniform(-0.5, 0.5, 14).astype(np.float32)
    ipc_in, ipc_out, step, errors = [], [], [], 0
    names = ["preprocess", "vision", "projector", "prefill", "decode", "m2tok", "total"]
    stages = {n: [] for n in names}
    obs_to_chunk = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        seq = client.send_observation(frame, qpos, "pick up the cube")
        c = client.wait_chunk(seq, timeout=30)
        now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        if c.error:
            errors += 1
            continue
        ipc_in.append((c.received_ns - c.obs_capture_ns) / 1e3)
        ipc_out.append((now - c.published_ns) / 1e3)
        step.append(c.stage_us[6])
        obs_to_chunk.append((c.published_ns - c.obs_capture_ns) / 1e3)
        for i, n in enumerate(names):
            stages[n].append(c.stage_us[i])
    p = lambda v, q: round(float(np.percentile(v, q)), 1) if v else None
    print(json.dumps({"messages": len(step) + errors, "errors": errors,
                      "ipc_in_p50_us": p(ipc_in, 50), "ipc_in_p99_us": p(ipc_in, 99),
                      "ipc_out_p50_us": p(ipc_out, 50), "ipc_out_p99_us": p(ipc_out, 99),
                      "step_p50_us": p(step, 50), "step_p99_us": p(step, 99),
                      "obs_to_chunk_p50_us": p(obs_to_chunk, 50), "obs_to_chunk_p99_us": p(obs_to_chunk, 99),
                      "stages_p50_us": {n: p(v, 50) for n, v in stages.items()},
                      "stages_p99_us": {n: p(v, 99) for n, v in stages.items()}}))


if __name__ == "__main__":
    main()
