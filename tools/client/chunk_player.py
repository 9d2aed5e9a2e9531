"""Robot-side chunk players for a Python driver of `m2tokd`: which joint target to send at
each control tick, given the chunks received so far.

A chunk's step `k` is the target for tick `start + k`, where `start` is the tick its
observation was captured at (a chunk that arrives `d` ticks late has its first `d` steps
in the past). Two players, the same ones the daemon's own CAN loop has
(`runtime/src/daemon/schedule.rs`, `Overlap::Switch` and `Overlap::Ensemble`):

- `SwitchPlayer`: the newest chunk alone, from the tick it arrives;
- `EnsemblePlayer`: temporal ensembling as in the ACT paper (Zhao et al. 2023, §3.3): the
  target of tick `t` is the weighted mean of every kept chunk's step for `t`, weight
  `exp(-m·i)` for the `i`-th oldest prediction of that tick (ACT's convention: `m > 0`
  trusts older predictions more, `m = 0` is the plain mean, `m < 0` favours newer ones).
  A policy asked at every tick (or as often as it can answer) then moves smoothly
  instead of jumping at each chunk boundary.

Both allocate nothing per tick beyond one target array and keep at most `keep` chunks.
"""
import numpy as np


class SwitchPlayer:
    """Plays the newest chunk; `None` once it has run out (the caller holds)."""

    def __init__(self):
        self.chunk, self.start = None, 0

    def offer(self, actions, start):
        """Takes `actions` (steps × joints) captured at tick `start` in place of the chunk playing."""
        self.chunk, self.start = np.asarray(actions, np.float32), int(start)

    def at(self, tick):
        """The target of `tick`, or `None` when no chunk covers it."""
        if self.chunk is None:
            return None
        k = tick - self.start
        return self.chunk[k] if 0 <= k < len(self.chunk) else None

    def clear(self):
        self.chunk = None


class EnsemblePlayer:
    """Temporal ensembling of overlapping chunks (ACT's weights `exp(-m·i)`, `i = 0` the
    oldest prediction of the tick); keeps the `keep` newest chunks."""

    def __init__(self, m=0.01, keep=64):
        if not np.isfinite(m):
            raise ValueError(f"ensemble decay must be finite, got {m}")
        if keep < 1:
            raise ValueError(f"keep must be at least 1, got {keep}")
        self.m, self.keep = float(m), int(keep)
        self.chunks = []  # (start, actions), oldest first

    def offer(self, actions, start):
        """Adds `actions` (steps × joints) captured at tick `start` as the newest prediction."""
        self.chunks.append((int(start), np.asarray(actions, np.float32)))
        if len(self.chunks) > self.keep:
            del self.chunks[0]

    def at(self, tick):
        """The ensembled target of `tick`, or `None` when no kept chunk covers it; chunks that
        end before `tick` are forgotten (time only runs forward)."""
        self.chunks = [(s, a) for s, a in self.chunks if tick < s + len(a)]
        steps = [a[tick - s] for s, a in self.chunks if s <= tick]  # oldest first
        if not steps:
            return None
        # Weights relative to the heaviest (oldest for m >= 0, newest for m < 0): none
        # exceeds 1, so a large |m| cannot overflow.
        i = np.arange(len(steps)) - (len(steps) - 1 if self.m < 0 else 0)
        w = np.exp(-self.m * i)
        return (w[:, None] * np.stack(steps)).sum(0).astype(np.float32) / np.float32(w.sum())

    def clear(self):
        self.chunks = []
