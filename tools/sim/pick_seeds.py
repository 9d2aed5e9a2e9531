#!/usr/bin/env python3
"""Seeds whose objects start in a chosen part of the scene: the first COUNT seeds from
FIRST whose start-pose coordinate (outcome_by_pose.COORDS' names) is below a value, as the
comma-separated list closed_loop.py --seeds takes. A DAgger round aimed at where the policy
fails (outcome_by_pose's low rows) collects on these.

usage: .venv-sim/bin/python tools/sim/pick_seeds.py [--task transfer_cube] --from 3500 --count 130
       --below "cube y=0.47"
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from sim.outcome_by_pose import COORDS  # noqa: E402


def pick(sample, first, count, index, below, limit=100_000):
    """The first `count` seeds from `first` whose pose `sample(seed)[index]` < `below`."""
    out, seed = [], first
    while len(out) < count:
        if seed - first >= limit:
            raise ValueError(f"fewer than {count} of {limit} seeds from {first} start below {below}")
        if sample(seed)[index] < below:
            out.append(seed)
        seed += 1
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", choices=sorted(COORDS), default="transfer_cube")
    ap.add_argument("--from", dest="first", type=int, required=True)
    ap.add_argument("--count", type=int, required=True)
    ap.add_argument("--below", required=True, metavar="'NAME=VALUE'")
    a = ap.parse_args()
    name, _, value = a.below.partition("=")
    index = {n: i for i, n, _ in COORDS[a.task]}.get(name.strip())
    if index is None or not value:
        sys.exit(f"pick_seeds: --below takes one of {[n for _, n, _ in COORDS[a.task]]}=VALUE, not {a.below!r}")
    from closed_loop import TASKS
    try:
        seeds = pick(TASKS[a.task][2], a.first, a.count, index, float(value))
    except ValueError as e:
        sys.exit(f"pick_seeds: {e}")
    print(",".join(map(str, seeds)))


if __name__ == "__main__":
    main()
