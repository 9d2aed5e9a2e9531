#!/usr/bin/env python3
"""The README's charts render from what the benches write: the latency chart from the
committed `benches/results/vla_latency.md`, the jitter chart from daemon log lines in the
format `m2tokd` prints at exit (copied from runtime/src/daemon/mod.rs).

usage: python -m test_plots OUT_DIR   (in tools/)
"""
import sys
from pathlib import Path

import plots

LOG = """2026-12-16T22:08:38.472Z INFO  m2tokd: chunk delay in consumed actions: mean 1.79; histogram 0..7 [0, 699, 1793, 49, 3, 5, 15, 8], too late 226
2026-12-16T22:08:38.472Z INFO  m2tokd: 10302 control ticks; lateness p50 21 µs, p99 1702 µs, max 20367 µs; 3368 steps, 226 deadline misses, 0 bad inputs
2026-12-16T22:08:38.472Z INFO  m2tokd: lateness histogram: ticks below [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000, 100000] µs, and above: [300, 4000, 4500, 900, 40, 60, 200, 250, 3, 11, 4, 1, 0, 0]
"""


def main():
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    passed = 0
    plots.latency(Path(__file__).resolve().parent.parent / "benches/results/vla_latency.md", out / "latency.png")
    assert (out / "latency.png").stat().st_size > 10_000
    passed += 1
    (out / "d.log").write_text(LOG)
    bounds, counts, delays, late = plots.parse_jitter_log(out / "d.log")
    assert len(counts) == len(bounds) + 1 and sum(counts) > 0 and late == 226 and delays[2] == 1793
    plots.jitter(out / "jitter.png", [("a", out / "d.log"), ("b", out / "d.log")])
    assert (out / "jitter.png").stat().st_size > 10_000
    passed += 1
    print(f"test_plots: {passed} passed, 0 failed")


if __name__ == "__main__":
    main()
