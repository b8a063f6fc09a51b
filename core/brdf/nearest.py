"""Nearest neighbours among small point sets (the BRDF cut's leaf centres), by brute force
in blocks of rows: a few thousand points, so a tree search would not pay."""
from __future__ import annotations

import numpy as np


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a_i - b_j|^2 (n, m) for points a (n, 3), b (m, 3), coordinate by coordinate in place:
    the (n, m, 3) temporary and its sum over a 3-long axis cost 5x more (same values)."""
    out = np.subtract.outer(a[:, 0], b[:, 0])
    out *= out
    tmp = np.empty_like(out)
    for j in (1, 2):
        np.subtract.outer(a[:, j], b[:, j], out=tmp)
        tmp *= tmp
        out += tmp
    return out


def nearest(a: np.ndarray, b: np.ndarray, k: int, block: int = 4096, skip_self: bool = False
            ) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest points of b (m, 3) to each point of a (n, 3), unordered: indices (n, k)
    into b and their squared distances (n, k). ``skip_self``: a is b, and no point is its own
    neighbour. ``block`` rows of a at a time, so memory stays O(block * m)."""
    near = np.empty((len(a), k), np.int64)
    d2 = np.empty((len(a), k), np.result_type(a, b))
    for s0 in range(0, len(a), block):
        dist2 = squared_distances(a[s0:s0 + block], b)
        if skip_self:
            dist2[np.arange(len(dist2)), np.arange(s0, s0 + len(dist2))] = np.inf
        nb = np.argpartition(dist2, k - 1, 1)[:, :k]
        near[s0:s0 + block], d2[s0:s0 + block] = nb, np.take_along_axis(dist2, nb, 1)
    return near, d2
