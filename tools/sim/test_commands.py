"""blend_start: the scripted run's first-step jump becomes a smooth start (run by tools/test.sh)."""
import numpy as np

from sim.commands import blend_start


def main():
    rng = np.random.default_rng(0)
    c = np.cumsum(rng.normal(0, 0.005, (400, 14)), 0).astype(np.float32)
    c[1:, :6] += 0.74  # the end-effector scene's jump after the home pose
    out = blend_start(c, 25)
    arm = [i for i in range(14) if i not in (6, 13)]
    steps = np.abs(np.diff(out[:, arm], axis=0)).max()
    checks = {
        "largest per-step change below 0.06 rad (was 0.74)": steps < 0.06,
        "starts at the home pose": np.array_equal(out[0], c[0]),
        "the trajectory itself from step 25 on": np.array_equal(out[25:], c[25:]),
        "grippers untouched": np.array_equal(out[:, [6, 13]], c[:, [6, 13]]),
    }
    for name, ok in checks.items():
        print(f"{'ok' if ok else 'FAILED'}: blend_start {name}")
    raise SystemExit(0 if all(checks.values()) else 1)


if __name__ == "__main__":
    main()
