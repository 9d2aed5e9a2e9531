#!/usr/bin/env python3
"""The scripted Insertion demonstrations (aloha_demos.py, in .venv-sim): on held-out seeds
the peg ends on the socket's pin (reward 4 at the final step) in at least 80 % of clean
episodes, the bar the demonstration generator has to meet for a dataset worth training
on (the script before the aligned push reached 4 of 20); and the correction it applies is
measured, not constant (it differs between seeds).

usage: MUJOCO_GL=egl .venv-sim/bin/python tools/sim/test_insertion.py [SEEDS]
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import aloha_demos  # noqa: E402

FIRST_SEED = 5000  # never used for training data (train_policy.sh, recon.sh use 0–1039)


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    passed, failed = 0, 0

    def check(name, ok, detail=""):
        nonlocal passed, failed
        passed, failed = passed + bool(ok), failed + (not ok)
        print(f"{'ok' if ok else 'FAILED'}: {name} {detail}")

    eps = [aloha_demos.record("insertion", FIRST_SEED + s) for s in range(n)]
    ok = [e["final_reward"] == 4 for e in eps]
    check("insertion: the peg ends on the pin in >= 80 % of seeds", sum(ok) >= 0.8 * n,
          f"({sum(ok)}/{n}; final rewards {[int(e['final_reward']) for e in eps]})")
    shifts = np.array([e["peg_shift"] for e in eps])
    check("insertion: the approach is corrected per seed", np.ptp(shifts[:, 1:], axis=0).max() > 1e-3,
          f"(y, z shifts {np.round(shifts[:, 1:], 4).tolist()})")
    print(f"test_insertion: {passed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
