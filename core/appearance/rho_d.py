"""rho_d per point (paper eq. 6): a streaming histogram of L / D per point and channel.

Each registered RGB sample of point i adds one count to the bin of L / D_i in its
channel. rho_d is then the 10th percentile of those ratios (the paper's choice over
the minimum, for robustness to mis-registration), read from the cumulative histogram
with log-linear interpolation inside the bin.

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
        c = self.counts.astype(np.float32)
        tot = c.sum(-1, keepdims=True)
        cum = np.cumsum(c, -1)
        target = q * tot
        # First bin whose cumulative count reaches the target, then the fraction inside it.
        k = np.minimum((cum < target).sum(-1), N_BINS - 1)
        below = np.take_along_axis(cum, k[..., None], -1)[..., 0] - np.take_along_axis(c, k[..., None], -1)[..., 0]
        inbin = np.take_along_axis(c, k[..., None], -1)[..., 0]
        frac = np.clip((target[..., 0] - below) / np.maximum(inbin, 1.0), 0.0, 1.0)
        width = (LOG2_HI - LOG2_LO) / N_BINS
        rho = np.exp2(LOG2_LO + (k + frac) * width)
        seen = tot[:, :, 0].min(-1) > 0
        return np.where(seen[:, None], rho, 0.0).astype(np.float32), seen


def ratio_bin(ratio: np.ndarray) -> np.ndarray:
    """Ratios (...) -> bin index (...) int64 in [0, N_BINS)."""
    x = np.log2(np.maximum(ratio, 2.0 ** (LOG2_LO - 1)))
    b = np.floor((x - LOG2_LO) / (LOG2_HI - LOG2_LO) * N_BINS)
    return np.clip(b, 0, N_BINS - 1).astype(np.int64)
