"""rho_d per point (paper eq. 6): a streaming histogram of L / D per point and channel.

Each registered RGB sample of point i adds one count to the bin of L / D_i in its
channel. rho_d is then the 10th percentile of those ratios (the paper's choice over
the minimum, for robustness to mis-registration), read from the cumulative histogram
with log-linear interpolation inside the bin. Once the highlights are taken out of the
samples (the stage's refine passes) a trimmed mean serves better (:meth:`trimmed_mean`).

Bins: N_BINS = 128 log-spaced over [2^-8, 2^1] (14.2 bins per octave, 5 % wide), with
ratios outside clamped into the end bins (a ratio above 2 is a highlight, never the
10th percentile of a physical albedo). Memory: N * 3 * 128 * 2 B (uint16), i.e.
76.8 MB at 100,000 points x 3 channels, whatever the number of frames.
Counts saturate at 65535 samples per point.

Updates are numpy in place: a point appears at most once per frame (registration
returns ascending unique indices), so a fancy-indexed += has no collisions and costs O(M).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_BINS = 128
LOG2_LO, LOG2_HI = -8.0, 1.0
PERCENTILE = 0.10


@dataclass
class RhoDHistogram:
    """counts (N, 3, N_BINS) uint16; seen (N,) int32 frames in which the point got a sample."""

    counts: np.ndarray
    seen: np.ndarray

    @classmethod
    def empty(cls, n_points: int) -> "RhoDHistogram":
        return cls(np.zeros((n_points, 3, N_BINS), np.uint16), np.zeros(n_points, np.int32))

    @property
    def nbytes(self) -> int:
        return int(self.counts.nbytes + self.seen.nbytes)

    def add(self, idx: np.ndarray, ratio: np.ndarray) -> None:
        """idx (M,) unique point indices, ratio (M, 3) L / D (finite, >= 0)."""
        if len(idx) > 1 and not np.all(np.diff(idx) > 0):
            raise ValueError("RhoDHistogram.add: point indices must be ascending and unique within a frame "
                             "(as project_visible returns them)")
        b = ratio_bin(ratio)
        flat = self.counts.reshape(-1)
        fi = (idx[:, None] * 3 + np.arange(3)) * N_BINS + b
        # One gather and one scatter: each read of the 77 MB histogram misses the cache.
        c = flat[fi]
        c += c != np.iinfo(np.uint16).max
        flat[fi] = c
        self.seen[idx] += 1

    def percentile(self, q: float = PERCENTILE) -> tuple[np.ndarray, np.ndarray]:
        """rho_d (N, 3) float32 at quantile q and a mask (N,) of points with samples.

        Unseen points get 0 and mask False: the finalize stage fills them.
        """
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"RhoDHistogram.percentile: q={q} must be between 0 and 1")
        n = len(self.counts)
        rows = self.counts.reshape(n * 3, N_BINS)
        k = np.empty(n * 3, np.int64)
        frac = np.empty(n * 3, np.float32)
        tot = np.empty(n * 3, np.float32)
        for a in range(0, len(rows), _CHUNK_ROWS):
            k[a:a + _CHUNK_ROWS], frac[a:a + _CHUNK_ROWS], tot[a:a + _CHUNK_ROWS] = \
                _crossing(rows[a:a + _CHUNK_ROWS], np.float32(q))
        width = (LOG2_HI - LOG2_LO) / N_BINS
        rho = np.exp2(LOG2_LO + (k + frac) * width).reshape(n, 3)
        seen = tot.reshape(n, 3).min(-1) > 0
        return np.where(seen[:, None], rho, 0.0).astype(np.float32), seen


    def trimmed_mean(self, trim: float) -> tuple[np.ndarray, np.ndarray]:
        """rho_d (N, 3) float32, the mean of each point's ratios between its ``trim`` and
        1 - ``trim`` quantiles (0 <= trim < 0.5; 0.25 is the interquartile mean), and the mask
        (N,) of points with samples, as :meth:`percentile`. trim = 0.5 reads the median.

        A bin counts as its samples' mean, log-uniform inside it ((hi - lo) / ln(hi / lo));
        the bins that straddle a quantile count in part. With ~20 samples of 20 % spread per
        point, the interquartile mean's noise is about 10 % below the median's (it uses more
        of the samples) and it still leaves out a stray highlight or a mis-registered pixel.
        """
        if not 0.0 <= trim <= 0.5:
            raise ValueError(f"RhoDHistogram.trimmed_mean: trim={trim} must be between 0 and 0.5")
        if trim == 0.5:
            return self.percentile(0.5)
        n = len(self.counts)
        rows = self.counts.reshape(n * 3, N_BINS)
        mean = np.empty(n * 3, np.float32)
        tot = np.empty(n * 3, np.float32)
        for a in range(0, len(rows), _CHUNK_ROWS):
            c = rows[a:a + _CHUNK_ROWS].astype(np.float32)
            cum = c @ _UP_TO_ALL                              # inclusive prefix sums, exact below 2^24
            t = cum[:, -1:]
            # each bin's count inside [trim, 1 - trim] of the row's total
            inside = np.clip(np.minimum(cum, (1 - trim) * t) - np.maximum(cum - c, trim * t), 0.0, None)
            w = inside.sum(1)
            mean[a:a + _CHUNK_ROWS] = (inside @ _BIN_MEANS) / np.maximum(w, np.float32(1e-12))
            tot[a:a + _CHUNK_ROWS] = t[:, 0]
        seen = tot.reshape(n, 3).min(-1) > 0
        return np.where(seen[:, None], mean.reshape(n, 3), 0.0).astype(np.float32), seen


# The percentile's search runs in two levels, blocks of _BLOCK bins and then the bins of one
# block, with the cumulative counts as float32 matrix products (exact: counts stay below 2^24),
# over _CHUNK_ROWS histogram rows at a time so that the temporaries stay in the cache. numpy's
# cumulative sum along 128-long rows costs 10x more, and whole-array temporaries are 150 MB.
_BLOCK = 16
_N_BLOCKS = N_BINS // _BLOCK
_CHUNK_ROWS = 8192
# (N_BINS, N_BLOCKS + 1): column j sums the bins of the blocks before block j (column 0 is
# zero, the last column the row's total).
_BEFORE_BLOCK = (np.arange(N_BINS)[:, None] // _BLOCK < np.arange(_N_BLOCKS + 1)[None, :]).astype(np.float32)
_UP_TO_BIN = np.triu(np.ones((_BLOCK, _BLOCK), np.float32))   # (BLOCK, BLOCK) inclusive prefix sums
_UP_TO_ALL = np.triu(np.ones((N_BINS, N_BINS), np.float32))    # (N_BINS, N_BINS) the same over a row
_EDGES = np.exp2(LOG2_LO + np.arange(N_BINS + 1) * (LOG2_HI - LOG2_LO) / N_BINS)
_BIN_MEANS = ((_EDGES[1:] - _EDGES[:-1]) / np.log(_EDGES[1:] / _EDGES[:-1])).astype(np.float32)   # (N_BINS,)


def _crossing(counts: np.ndarray, q: np.float32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """counts (R, N_BINS) uint16, 0 <= q <= 1 -> per row: the first bin k whose cumulative count
    reaches q of the total, the fraction of bin k's count below that target, and the total
    ((R,) int64, float32, float32)."""
    r = np.arange(len(counts))
    before = counts.astype(np.float32) @ _BEFORE_BLOCK                  # (R, N_BLOCKS + 1)
    tot = before[:, -1]
    target = q * tot
    # The first block, then bin, whose cumulative count reaches the target: one always does, the
    # row's total being at least q of itself (argmax finds the first True).
    j = np.argmax(before[:, 1:] >= target[:, None], 1)
    inside = counts.reshape(len(counts), _N_BLOCKS, _BLOCK)[r, j].astype(np.float32)   # (R, BLOCK)
    cum = before[r, j][:, None] + inside @ _UP_TO_BIN
    kk = np.argmax(cum >= target[:, None], 1)
    inbin = inside[r, kk]
    below = cum[r, kk] - inbin
    frac = np.clip((target - below) / np.maximum(inbin, np.float32(1.0)), 0.0, 1.0)
    return j * _BLOCK + kk, frac, tot


def ratio_bin(ratio: np.ndarray) -> np.ndarray:
    """Ratios (...) -> bin index (...) int64 in [0, N_BINS)."""
    x = np.log2(np.maximum(ratio, 2.0 ** (LOG2_LO - 1)))
    b = np.floor((x - LOG2_LO) / (LOG2_HI - LOG2_LO) * N_BINS)
    return np.clip(b, 0, N_BINS - 1).astype(np.int64)
