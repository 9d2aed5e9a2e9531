"""The baseline action tokenizers of SPEC §3 that need no training loop: binning
(OpenVLA) and FAST (DCT + byte-pair encoding). All work on the same samples as M²Tok:
one arm's chunk, [T, A], here in-chunk deltas.
"""
import numpy as np
from tokenizers import Tokenizer, models, trainers


def dct_matrix(t):
    """Orthonormal DCT-II as a t × t matrix D: coefficients = D @ x, and x = Dᵀ @ coefficients."""
    n = np.arange(t)
    d = np.sqrt(2.0 / t) * np.cos(np.pi * (2 * n[None, :] + 1) * n[:, None] / (2 * t))
    d[0] /= np.sqrt(2.0)
    return d


class Binning:
    """Per step and dimension, 256 uniform bins over [-1, 1] after mapping each dimension's
    1st/99th percentiles (of the training data) to -1/1; decodes to bin centres."""

    def __init__(self, bins=256):
        self.bins = bins

    def fit(self, x):
        flat = x.reshape(-1, x.shape[-1])
        self.lo, self.hi = np.percentile(flat, 1, axis=0), np.percentile(flat, 99, axis=0)
        self.hi = np.where(self.hi - self.lo < 1e-8, self.lo + 1e-8, self.hi)
        return self

    def encode(self, x):
        u = np.clip(2 * (x - self.lo) / (self.hi - self.lo) - 1, -1, 1)
        return np.minimum(((u + 1) / 2 * self.bins).astype(np.int64), self.bins - 1).reshape(len(x), -1)

    def decode(self, ids, shape):
        u = (ids.reshape(len(ids), *shape) + 0.5) / self.bins * 2 - 1
        return (u + 1) / 2 * (self.hi - self.lo) + self.lo

    def tokens_per_chunk(self, shape):
        return int(np.prod(shape))


class FastDecodeError(ValueError):
    """A FAST token sequence that does not decode to exactly T × A coefficients."""


class Fast:
    """FAST: DCT-II along time (orthonormal) × scale, rounded half-to-even, flattened
    frequency-major, shifted to non-negative integers, then a byte-pair encoding fitted
    on the training chunks (HF `tokenizers`, one character per integer).

    With `normalize`, each dimension is first mapped from its training 1st/99th
    percentiles to [-1, 1], as FAST's authors prescribe; without it the scale applies
    to raw units (radians), where small deltas all round to zero."""

    BASE = 0x100  # characters start here, clear of ASCII/control

    def __init__(self, scale=10.0, vocab=1024, normalize=False):
        self.scale, self.vocab, self.normalize = scale, vocab, normalize
        self.lo = self.hi = None

    def _to_unit(self, x):
        return x if self.lo is None else 2 * (x - self.lo) / (self.hi - self.lo) - 1

    def _from_unit(self, u):
        return u if self.lo is None else (u + 1) / 2 * (self.hi - self.lo) + self.lo

    def _ints(self, x):
        x = self._to_unit(x.astype(np.float64))
        c = np.einsum("ft,nta->nfa", dct_matrix(x.shape[1]), x) * self.scale
        q = np.rint(c).astype(np.int64)  # numpy rounds half to even
        # [N, T, A] with T indexing frequency after the DCT: row-major order is already
        # frequency-major (every dimension's frequency 0, then frequency 1, ...).
        return q.reshape(len(x), -1)

    def _strings(self, ints):
        return ["".join(chr(self.BASE + int(v) - self.min_token) for v in row) for row in ints]

    def fit(self, x):
        self.shape = x.shape[1:]
        if self.normalize:
            flat = x.reshape(-1, x.shape[-1]).astype(np.float64)
            self.lo, self.hi = np.percentile(flat, 1, axis=0), np.percentile(flat, 99, axis=0)
            self.hi = np.where(self.hi - self.lo < 1e-8, self.lo + 1e-8, self.hi)
        ints = self._ints(x)
        self.min_token, self.max_token = int(ints.min()), int(ints.max())
        # Every integer of the fitted range is in the alphabet, so unseen values inside it
        # still encode; values outside it are clipped to it (and counted) by `encode`.
        alphabet = [chr(self.BASE + v) for v in range(self.max_token - self.min_token + 1)]
        tok = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(vocab_size=max(self.vocab, len(alphabet) + 1), initial_alphabet=alphabet,
                                      show_progress=False, max_token_length=64)
        tok.train_from_iterator(self._strings(ints), trainer=trainer)
        self.tok = tok
        return self

    def encode(self, x):
        """Variable-length id lists, one per chunk. Coefficients outside the range seen in
        fitting are clipped to it; `self.clipped` counts them."""
        ints = self._ints(x)
        self.clipped = int(((ints < self.min_token) | (ints > self.max_token)).sum())
        ints = np.clip(ints, self.min_token, self.max_token)
        return [e.ids for e in self.tok.encode_batch(self._strings(ints))]

    def decode(self, ids):
        t, a = self.shape
        out = np.zeros((len(ids), t, a), np.float32)
        for i, seq in enumerate(ids):
            text = "".join(self.tok.id_to_token(j) or "" for j in seq)
            vals = np.array([ord(ch) - self.BASE + self.min_token for ch in text], np.float64)
            if vals.size != t * a:
                raise FastDecodeError(f"chunk {i}: {vals.size} coefficients decoded, expected {t * a}")
            out[i] = self._from_unit(dct_matrix(t).T @ (vals.reshape(t, a) / self.scale))
        return out
