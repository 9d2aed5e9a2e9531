#!/usr/bin/env python3
"""Where in the scene a policy fails: closed-loop runs' outcomes (closed_loop.py --json)
by the objects' seeded start pose. Each seed's rate (the share of the runs given that reach
the task's last stage at any tick, ACT's criterion) is one sample; the seeds are split into
equal-count bins along each pose coordinate and the table gives each bin's mean rate, so a
region the policy has not learnt (a cube near the edge of the sampled area) shows as a low
row whatever the run-to-run spread of single seeds.

A JSON written before episodes named their seed (closed_loop.py --seeds) takes its first
seed after a colon: `RUN.json:1050`.

usage: .venv-sim/bin/python tools/sim/outcome_by_pose.py [--task transfer_cube] [--bins 5]
       RUN.json[:FIRST_SEED]...
"""
import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

# Per task: the start-pose coordinates the table bins by (index into the pose, name, unit).
COORDS = {
    "transfer_cube": [(0, "cube x", "m"), (1, "cube y", "m")],
    "insertion": [(0, "peg x", "m"), (1, "peg y", "m"), (7, "socket x", "m"), (8, "socket y", "m")],
}


def seed_rates(runs):
    """{seed: share of its episodes that reached the last stage} over `runs`, a list of
    (closed_loop JSON dict, first seed or None)."""
    hits = defaultdict(list)
    for summary, first in runs:
        for e in summary["episodes"]:
            seed = e.get("seed")
            if seed is None:
                if first is None:
                    raise ValueError(f"episode {e['episode']} names no seed: give the run's first seed as RUN.json:SEED")
                seed = first + e["episode"]
            hits[int(seed)].append(bool(e["reached_max"]))
    return {s: float(np.mean(v)) for s, v in hits.items()}


def rates_by_quantile(values, rates, bins):
    """[(low, high, seeds in the bin, mean rate)] over `bins` bins of equal seed count along
    `values` (each seed in exactly one bin, the bins in increasing order of value)."""
    values, rates = np.asarray(values, float), np.asarray(rates, float)
    if len(values) != len(rates) or len(values) < bins:
        raise ValueError(f"{len(values)} values, {len(rates)} rates, {bins} bins")
    order = np.argsort(values, kind="stable")
    return [(float(values[i[0]]), float(values[i[-1]]), len(i), float(rates[i].mean()))
            for i in np.array_split(order, bins)]


def read_run(arg):
    path, _, first = arg.partition(":")
    return json.loads(Path(path).read_text()), (int(first) if first else None)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--task", choices=sorted(COORDS), default="transfer_cube")
    ap.add_argument("--bins", type=int, default=5)
    a = ap.parse_args()
    try:
        rates = seed_rates([read_run(r) for r in a.runs])
    except (ValueError, KeyError, OSError) as e:
        sys.exit(f"outcome_by_pose: {e}")
    from closed_loop import TASKS  # the simulator's venv: the seeded pose samplers
    sample = TASKS[a.task][2]
    seeds = sorted(rates)
    poses = np.array([sample(s) for s in seeds])
    r = [rates[s] for s in seeds]
    print(f"{len(seeds)} seeds from {len(a.runs)} runs; mean rate over seeds {100 * np.mean(r):.0f} %\n")
    print("| coordinate | bin (low – high) | seeds | reward 4 reached |")
    print("|---|---|---|---|")
    for idx, name, unit in COORDS[a.task]:
        for lo, hi, n, rate in rates_by_quantile(poses[:, idx], r, a.bins):
            print(f"| {name} | {lo:.3f} – {hi:.3f} {unit} | {n} | {100 * rate:.0f} % |")


if __name__ == "__main__":
    main()
