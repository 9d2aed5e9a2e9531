"""blend_start: the scripted run's first-step jump becomes a smooth start; NearestTickExpert
answers states on and off the demonstration (run by tools/test.sh)."""
import numpy as np

from sim.commands import NearestTickExpert, blend_start


def expert_checks(rng):
    k = 8
    qd = np.cumsum(rng.normal(0, 0.02, (200, 14)), 0)
    qd[100:130] = qd[100]  # a wait: the arms still while a gripper closes
    act = qd + 0.01 * rng.standard_normal(qd.shape)
    on_path, ex = [], NearestTickExpert(act, qd, k)
    for t in range(0, 96, k):
        on_path.append(ex(qd[t])[0] == t)
    ex = NearestTickExpert(act, qd, k)
    ex.last = 40
    off = qd[44] + rng.normal(0, 0.01, 14)  # off the path, nearest tick 44
    t_off, chunk = ex(off)
    ex = NearestTickExpert(act, qd, k)
    ex.last = 60
    t_back, _ = ex(qd[20])  # an earlier phase's pose: the expert does not go back to it
    ex = NearestTickExpert(act, qd, k)
    ex.last = 100
    t_wait, _ = ex(qd[100])
    ex = NearestTickExpert(act, qd, k, return_ticks=16, max_return=0.15)
    ex.last = 40
    q0 = qd[44].copy()
    q0[3] += 1.0  # a forearm roll a radian off the path
    q0[5] += 0.05
    t_ret, ret = ex(q0)
    back = q0 - qd[t_ret] - (ret - act[t_ret:t_ret + k])  # how far each row has come back to the path
    off5 = (q0 - qd[t_ret])[5]
    return {
        "expert: returning, a radian-off joint comes back by the cap (0.15 rad) over a chunk":
        abs(back[-1, 3] - 0.15) < 1e-9,
        "expert: returning, a near joint comes back along the ramp (half its offset in 8 of 16 ticks)":
        abs(back[-1, 5] - off5 / 2) < 1e-9 and abs(back[0, 5] - off5 / 16) < 1e-9 and abs(off5) > 0.01,
        "expert: returning, grippers keep the demonstrated commands": np.array_equal(ret[:, [6, 13]],
                                                                                   act[t_ret:t_ret + k, [6, 13]]),
        "expert: returning changes nothing on the path": np.array_equal(
            NearestTickExpert(act, qd, k, return_ticks=16, max_return=0.15)(qd[8])[1],
            NearestTickExpert(act, qd, k)(qd[8])[1]),
        "expert: on the demonstrated path it answers the tick the state is from": all(on_path),
        "expert: off the path it answers the nearest tick's absolute commands": t_off == 44
        and np.array_equal(chunk, act[44:44 + k]),
        "expert: never searches before its last answer": t_back >= 60,
        "expert: a wait does not hold it at the wait's first tick": t_wait == 100 + 2 * k,
    }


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
    checks = {f"blend_start {name}": ok for name, ok in checks.items()}
    checks.update(expert_checks(rng))
    for name, ok in checks.items():
        print(f"{'ok' if ok else 'FAILED'}: {name}")
    raise SystemExit(0 if all(checks.values()) else 1)


if __name__ == "__main__":
    main()
