#!/usr/bin/env python3
"""The README's charts render from what the benches write: the latency chart from the
committed `benches/results/vla_latency.md`, the jitter chart from daemon log lines in the
format `m2tokd` prints at exit (copied from runtime/src/daemon/mod.rs), including a delay
histogram shorter than 8 bins (the daemon prints up to the largest delay it saw), the
demo's closed-loop picture from a `sim/closed_loop.py --json` summary, and a video's stills.

usage: python -m test_plots OUT_DIR   (in tools/)
"""
import json
import sys
from pathlib import Path

import numpy as np

import plots

LOG = """2026-12-16T22:08:38.472Z INFO  m2tokd: chunk delay in consumed actions: mean 1.79; histogram 0..7 [0, 699, 1793, 49, 3, 5, 15, 8], too late 226
2026-12-16T22:08:38.472Z INFO  m2tokd: 10302 control ticks; lateness p50 21 µs, p99 1702 µs, max 20367 µs; 3368 steps, 226 deadline misses, 0 bad inputs
2026-12-16T22:08:38.472Z INFO  m2tokd: lateness histogram: ticks below [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000, 100000] µs, and above: [300, 4000, 4500, 900, 40, 60, 200, 250, 3, 11, 4, 1, 0, 0]
"""

SHORT = LOG.replace("histogram 0..7 [0, 699, 1793, 49, 3, 5, 15, 8], too late 226", "histogram 0..2 [4, 30, 9], too late 1")
STAGES = ["preprocess", "vision", "projector", "prefill", "decode", "m2tok", "total"]
SUMMARY = {"episodes": [{"success": True}, {"success": False}],
           "observation_to_chunk_ms": {"p50": 20.0, "p99": 31.0},
           "observation_to_chunk_ms_samples": [18.5, 20.0, 21.2, 31.0, 19.9],
           "stages_ms": {s: {"p50": 1.0 + i, "p99": 2.0 + i} for i, s in enumerate(STAGES)}}


def main():
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    passed = 0
    plots.latency(Path(plots.__file__).resolve().parent.parent / "benches/results/vla_latency.md", out / "latency.png")
    assert (out / "latency.png").stat().st_size > 10_000
    passed += 1
    (out / "d.log").write_text(LOG)
    bounds, counts, delays, late = plots.parse_jitter_log(out / "d.log")
    assert len(counts) == len(bounds) + 1 and sum(counts) > 0 and late == 226 and delays[2] == 1793
    plots.jitter(out / "jitter.png", [("a", out / "d.log"), ("b", out / "d.log")])
    assert (out / "jitter.png").stat().st_size > 10_000
    passed += 1
    (out / "short.log").write_text(SHORT)
    _, _, delays, late = plots.parse_jitter_log(out / "short.log")
    assert delays == [4, 30, 9] and late == 1, (delays, late)
    plots.jitter(out / "jitter_short.png", [("short", out / "short.log"), ("full", out / "d.log")])
    (out / "closed_loop.json").write_text(json.dumps(SUMMARY))
    plots.closed_loop(out / "closed_loop.png", out / "closed_loop.json", out / "short.log")
    assert (out / "closed_loop.png").stat().st_size > 10_000
    passed += 1
    rng = np.random.default_rng(0)
    frames = {t: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for t in (399, 0, 60, 120, 180)}
    plots.stills(out / "stills.png", frames, "five frames, an odd count")
    assert (out / "stills.png").stat().st_size > 10_000
    passed += 1
    print(f"test_plots: {passed} passed, 0 failed")


if __name__ == "__main__":
    main()
