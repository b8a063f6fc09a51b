"""Spatially coherent cluster labels over the BRDF cut's leaves: a Potts model.

Most leaves never see a highlight. The cut labels them from the clusters' centres and
their neighbours' votes one region at a time, while the leaves' own samples still tell
some of them which lobe they hold. This weighs both at once. Each leaf l takes the label
x_l that minimises

    E(x) = sum_l D_l(x_l) + beta * sum_{(l, m) in G} [x_l != x_m]

where G joins each leaf to its ``neighbours`` nearest leaves (by centre) and D_l (L, K) is

- the leaf's chi-square cost of each cluster's lobe (:func:`.brdf_cut.leaf_chi`), where the
  best and second-best lobes differ by at least ``min_chi`` (less is noise, and a small
  misfit summed over a large region that never saw its highlight would outweigh every
  boundary);
- plus ``keep`` where the label differs from the cut's own;
- and a hard constraint for ``fixed`` leaves (the ones whose buffers a cluster's fit
  pools: moving them would change the alphas) and for labels a leaf may not take.

E is minimised by min-sum loopy belief propagation with damped messages, started from
uniform messages; with fixed leaves pinned, the answer depends on the buffers alone.
"""
from __future__ import annotations

import numpy as np

from .nearest import nearest

PINNED = 1e6   # the cost of a forbidden label: larger than any sum of chi and edges it competes with


def leaf_edges(centres: np.ndarray, neighbours: int, block: int = 1024) -> np.ndarray:
    """Undirected edges (P, 2) int64 (i < j) joining each of the L points ``centres`` (L, 3)
    to its ``neighbours`` nearest others (:func:`.nearest.nearest`, ``block`` rows at a time)."""
    c = np.asarray(centres, np.float64)
    n = len(c)
    k = min(int(neighbours), n - 1)
    if k < 1:
        return np.zeros((0, 2), np.int64)
    near, _ = nearest(c, c, k, block, skip_self=True)
    pairs = np.sort(np.stack([np.repeat(np.arange(n), k), near.ravel()], 1), 1)
    return np.unique(pairs, axis=0)


def costs(chi: np.ndarray, n_entries: np.ndarray, labels: np.ndarray, fixed: np.ndarray,
          allowed: np.ndarray, keep: float, min_chi: float) -> np.ndarray:
    """Data costs D (L, K) from the lobes' chi-square excess over the best (L, K) of leaves
    with n_entries (L,) samples, the cut's labels (L,), fixed (L,) bool and allowed (K,)
    bool (labels a leaf that is not already in it may take)."""
    chi = np.asarray(chi, np.float64)
    L, K = chi.shape
    informative = (np.asarray(n_entries) > 2) & (np.sort(chi, 1)[:, 1] >= min_chi if K > 1 else False)
    D = np.where(informative[:, None], chi, 0.0)
    other = np.arange(K)[None] != np.asarray(labels)[:, None]
    D += float(keep) * other
    D += PINNED * (other & (np.asarray(fixed)[:, None] | ~np.asarray(allowed)[None]))
    return D


def solve(D: np.ndarray, edges: np.ndarray, beta: float, iters: int = 40, damp: float = 0.5) -> np.ndarray:
    """Labels (L,) minimising the Potts energy of data costs D (L, K) over edges (P, 2),
    by damped min-sum belief propagation: ``iters`` sweeps, each message a ``damp`` mix of
    the old one and the new."""
    D = np.asarray(D, np.float64)
    L, K = D.shape
    if len(edges) == 0 or K < 2:
        return D.argmin(1)
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    p = len(edges)
    rev = np.concatenate([np.arange(p, 2 * p), np.arange(p)])   # the message on the same edge, the other way

    def incoming(m):
        return np.stack([np.bincount(dst, m[:, j], minlength=L) for j in range(K)], 1)

    m = np.zeros((2 * p, K))
    for _ in range(int(iters)):
        h = (D + incoming(m))[src] - m[rev]
        new = np.minimum(h, h.min(1, keepdims=True) + float(beta))   # Potts: switch or stay
        new -= new.min(1, keepdims=True)
        m = damp * m + (1.0 - damp) * new
    return (D + incoming(m)).argmin(1)
