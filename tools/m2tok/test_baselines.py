#!/usr/bin/env python3
"""Binning and FAST on smooth synthetic chunks: bounded round-trip error, compression, and
FAST's wrong-length decode reported as an error.

usage: python -m m2tok.test_baselines
"""
import numpy as np

from m2tok.baselines import Binning, Fast, FastDecodeError


def main():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(0, 0.02, size=(3000, 8, 7)), axis=1)
    x = (x - x[:, :1]).astype(np.float32)  # in-chunk deltas, like M²Tok's samples
    train, val = x[:2500], x[2500:]

    b = Binning().fit(train)
    ids = b.encode(val)
    assert ids.shape == (500, 56) and ids.min() >= 0 and ids.max() < 256
    rec = b.decode(ids, (8, 7))
    inside = (val >= b.lo) & (val <= b.hi)
    half_bin = (b.hi - b.lo) / 256
    assert np.all(np.abs(rec - val)[inside] <= np.broadcast_to(half_bin, val.shape)[inside] + 1e-6)
    print(f"binning: mean L1 {np.abs(rec - val).mean():.5f}, 56 tokens per arm-chunk")

    f = Fast(scale=10, vocab=1024).fit(train)
    seqs = f.encode(val)
    rec = f.decode(seqs)
    # Rounding DCT coefficients to 1/scale bounds each coefficient's error by 0.05.
    assert np.abs(rec - val).max() <= 0.05 * np.sqrt(8) + 1e-6
    mean_len = np.mean([len(s) for s in seqs])
    assert mean_len < 56, "BPE must compress below one token per coefficient"
    print(f"fast: mean L1 {np.abs(rec - val).mean():.5f}, {mean_len:.1f} tokens per arm-chunk on average")
    fn = Fast(scale=10, vocab=1024, normalize=True).fit(train)
    seqs_n = fn.encode(val)
    rec_n = fn.decode(seqs_n)
    # In normalised units the rounding bound is the same; mapped back it scales by the range.
    bound = (0.05 * np.sqrt(8) + 1e-6) * (fn.hi - fn.lo) / 2
    assert np.all(np.abs(rec_n - val).max(axis=(0, 1)) <= bound)
    print(f"fast (normalised): mean L1 {np.abs(rec_n - val).mean():.5f}, "
          f"{np.mean([len(s) for s in seqs_n]):.1f} tokens per arm-chunk on average")
    try:
        f.decode([seqs[0][:-1]])
        raise AssertionError("a short sequence must be refused")
    except FastDecodeError as e:
        print(f"fast: truncated sequence refused ({e})")
    print("test_baselines: 1 passed, 0 failed")


if __name__ == "__main__":
    main()
