"""The robot-side chunk players (`client.chunk_player`) on hand-computed cases: the same
cases as the daemon's own `ChunkPlayer` tests (runtime/src/daemon/schedule.rs).

usage: python -m client.test_chunk_player
"""
import numpy as np

from client.chunk_player import EnsemblePlayer, SwitchPlayer


def chunk(start_value, steps=8, joints=14):
    """Step k of the chunk is `start_value + k` in every joint."""
    return np.repeat((start_value + np.arange(steps, dtype=np.float32))[:, None], joints, 1)


def main():
    m = 0.5
    w = np.exp(-m * np.arange(3))
    p = EnsemblePlayer(m)
    empty = p.at(0) is None
    for c in range(3):  # captured at ticks 0, 1, 2; step k of chunk c is 10c + k
        p.offer(chunk(10 * c), c)
    t2 = p.at(2)
    t8 = p.at(8)
    t9 = p.at(9)
    t10 = p.at(10)
    p.clear()
    cleared = p.at(10) is None

    flat = EnsemblePlayer(0.0, keep=4)
    for c in range(10):
        flat.offer(np.full((32, 14), c, np.float32), 0)

    extremes = []
    for m, want in ((-50.0, 9.0), (50.0, 0.0)):  # e^(50·9) apart: all weight on one end
        e = EnsemblePlayer(m)
        for c in range(10):
            e.offer(np.full((32, 14), c, np.float32), 0)
        extremes.append(np.allclose(e.at(5), want))

    s = SwitchPlayer()
    s.offer(chunk(100), 3)
    switch_ok = s.at(2) is None and s.at(3)[0] == 100 and s.at(10)[5] == 107 and s.at(11) is None
    s.offer(chunk(200), 5)
    switch_ok = switch_ok and s.at(5)[0] == 200

    refused = []
    for bad in ({"m": float("nan")}, {"keep": 0}):
        try:
            EnsemblePlayer(**bad)
        except ValueError:
            refused.append(True)
    checks = {
        "ensemble: nothing offered gives no target (the caller holds)": empty,
        "ensemble: tick 2 is the exp(-m·i)-weighted mean of 2, 11, 20, oldest first":
        np.allclose(t2, (2 * w[0] + 11 * w[1] + 20 * w[2]) / w.sum(), atol=1e-5),
        "ensemble: tick 8, the first chunk ended, mixes the other two":
        np.allclose(t8, (17 * w[0] + 26 * w[1]) / w[:2].sum(), atol=1e-5),
        "ensemble: tick 9 is the last chunk alone": np.allclose(t9, 27),
        "ensemble: all ran out gives no target": t10 is None,
        "ensemble: clear forgets every chunk": cleared,
        "ensemble: keeps only the newest chunks; m = 0 is the plain mean":
        np.allclose(flat.at(5), np.mean([6, 7, 8, 9])),
        "ensemble: a large |m| stays finite, all weight on the newest (m < 0) or oldest (m > 0)": all(extremes),
        "switch: the newest chunk alone, from its capture tick, nothing after it": bool(switch_ok),
        "bad decay or keep is refused": len(refused) == 2,
    }
    for name, ok in checks.items():
        print(f"{'ok' if ok else 'FAILED'}: {name}")
    print(f"chunk players: {sum(checks.values())} passed, {len(checks) - sum(checks.values())} failed")
    raise SystemExit(0 if all(checks.values()) else 1)


if __name__ == "__main__":
    main()
