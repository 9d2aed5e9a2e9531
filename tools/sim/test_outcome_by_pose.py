"""sim/outcome_by_pose.py's arithmetic (no simulator imports; run by tools/test.sh): per-seed
rates over runs, with and without seeds in the episodes, and equal-count bins that put
each seed in one bin in the order of its coordinate; sim/pick_seeds.py's choice of the
first seeds whose pose lies below a value."""
import numpy as np

from sim.outcome_by_pose import rates_by_quantile, seed_rates
from sim.pick_seeds import pick


def main():
    passed, failed = 0, 0

    def check(name, ok, detail=""):
        nonlocal passed, failed
        passed, failed = passed + bool(ok), failed + (not ok)
        print(f"{'ok' if ok else 'FAILED'}: {name} {detail}")

    old = {"episodes": [{"episode": 0, "reached_max": True}, {"episode": 1, "reached_max": False}]}
    new = {"episodes": [{"episode": 0, "seed": 1001, "reached_max": True}, {"episode": 1, "seed": 7, "reached_max": True}]}
    rates = seed_rates([(old, 1000), (new, None)])
    check("a seed's rate is over every run that ran it", rates == {1000: 1.0, 1001: 0.5, 7: 1.0}, f"({rates})")
    try:
        seed_rates([(old, None)])
        check("an episode without a seed and no first seed is refused", False)
    except ValueError as e:
        check("an episode without a seed and no first seed is refused", "RUN.json:SEED" in str(e), f"({e})")

    rng = np.random.default_rng(3)
    values = rng.uniform(0.4, 0.6, 23)  # 23 seeds in 5 bins: a ragged split
    rates = (values > 0.5).astype(float)
    bins = rates_by_quantile(values, rates, 5)
    check("the bins hold every seed once", sum(n for _, _, n, _ in bins) == 23 and [n for _, _, n, _ in bins] == [5, 5, 5, 4, 4],
          f"({[n for _, _, n, _ in bins]})")
    check("the bins follow the coordinate upwards",
          all(lo <= hi for lo, hi, _, _ in bins) and all(b[1] < c[0] for b, c in zip(bins, bins[1:])), f"({bins})")
    want = [float(rates[np.argsort(values)][i].mean()) for i in np.array_split(np.arange(23), 5)]
    check("each bin's rate is its seeds' mean", np.allclose([b[3] for b in bins], want), f"({bins} vs {want})")
    check("a region that fails shows as its bins' rate", bins[0][3] == 0.0 and bins[-1][3] == 1.0, f"({bins})")
    poses = {s: np.array([0.0, 0.4 + 0.2 * ((7 * s) % 10) / 10]) for s in range(100, 200)}
    got = pick(poses.__getitem__, 100, 6, 1, 0.47)
    want = [s for s in range(100, 200) if poses[s][1] < 0.47][:6]
    check("pick_seeds: the first seeds from FIRST below the value, in order", got == want and len(set(got)) == 6,
          f"({got} vs {want})")
    try:
        pick(poses.__getitem__, 100, 6, 1, 0.0, limit=50)
        check("pick_seeds: a value no seed starts below is refused", False)
    except ValueError as e:
        check("pick_seeds: a value no seed starts below is refused", "fewer than 6 of 50" in str(e), f"({e})")
    print(f"outcome_by_pose: {passed} passed, {failed} failed")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
