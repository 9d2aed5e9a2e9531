#!/usr/bin/env python3
"""How much of a closed loop's state the policy's training covered, in the state tokens it
reads: per joint, the bins (SPEC §2: 512 over [−3, 3] rad) its training samples visited, and
the fraction of observations recorded in closed loop (`closed_loop.py --record`) whose bin
that joint never visited, or no joint visited at all. A free embedding row of such a bin
(the released recipe: one learnt row per bin, shared by the 14 joints) has never been
trained, so the policy reads that joint as noise (`vla.train --state-embed smooth` is the
remedy measured in the README).

usage: python -m vla.state_coverage RUN_JSON RECORDED.npz [--bins 512] [--range -3 3] [--ticks FROM TO]
       (RUN_JSON: vla.train's run.json; its training episodes are read from HDF5 or LeRobot)
"""
import argparse
import json
from pathlib import Path

import h5py
import numpy as np

from vla.episodes import read_source
from vla.lerobot_episodes import LeRobotRef, run_sources
from vla.reference import state_bins


def training_bins(sources, bins, lo, hi, frame_hw):
    """[14, bins] visits per joint and bin over every stored frame's step (the samples)."""
    counts = np.zeros((14, bins), np.int64)
    for src in sources:
        if isinstance(src, LeRobotRef):
            ep = read_source(src, frame_hw, 1, 1)
            qpos = ep.qpos[ep.frame_steps]
        else:  # HDF5: the joints and the frames' steps only, not the frames
            with h5py.File(src, "r") as f:
                qpos = np.asarray(f["observations/qpos"])[np.asarray(f["observations/images/steps"])]
        b = state_bins(qpos, bins, lo, hi)
        for j in range(14):
            np.add.at(counts[j], b[:, j], 1)
    return counts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("recorded", type=Path)
    ap.add_argument("--bins", type=int, default=512)
    ap.add_argument("--range", type=float, nargs=2, default=(-3.0, 3.0))
    ap.add_argument("--ticks", type=int, nargs=2, metavar=("FROM", "TO"),
                    help="only observations of these control ticks [FROM, TO) of their episode")
    a = ap.parse_args()
    run = json.loads(a.run.read_text())
    # run.json holds the paths as the trainer was given them (relative to tools/ when run there).
    paths = run_sources(run, "train_episodes", Path(__file__).resolve().parents[1])
    frame_hw = tuple(int(v) for v in run.get("frame", "480x640").split("x"))
    counts = training_bins(paths, a.bins, *a.range, frame_hw)
    rec = np.load(a.recorded)
    keep = np.ones(len(rec["qpos"]), bool) if a.ticks is None else (rec["tick"] >= a.ticks[0]) & (rec["tick"] < a.ticks[1])
    loop = state_bins(rec["qpos"][keep], a.bins, *a.range)  # [N, 14]
    any_joint = counts.sum(0)
    print(f"{len(loop)} recorded observations, {len(paths)} training episodes")
    print("| joint | bins visited in training | loop: bin this joint never visited | loop: bin no joint visited |")
    print("|---|---|---|---|")
    for j in range(14):
        seen = counts[j][loop[:, j]]
        print(f"| {j} | {int((counts[j] > 0).sum())} | {(seen == 0).mean():.2f} | "
              f"{(any_joint[loop[:, j]] == 0).mean():.2f} |")


if __name__ == "__main__":
    main()
