"""Manual refinement of the clustering (paper §5.2), without rescanning.

The user paints a set of points into a cluster. The clusters losing or gaining points
are refitted from the BRDF cut's leaf buffers kept in the ReflectanceResult, the way the
stage fitted them (:func:`.brdf_cut.refresh`). Each cluster's pooled buffer is the sum of
its leaves' buffers, each with its pool weight: the stage leaves out the leaves of nodes
that were unreliable or far from their centre, so points painted from such a region into
a cluster that has pooled leaves leave its alpha as it was. A leaf split between clusters
counts for each in proportion to its points there (its samples cannot be told apart).
With the cut's "shared" alpha_fit, the alpha is then the shared fit over the cluster's
cut nodes, each node's buffer weighted the same way. Moving no point refits the stage's
own alphas.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .brdf_cut import fit_clusters, pool_weights, range_sums, shared_alphas
from .fit import cluster_ok
from .stage import ReflectanceResult, determined_sigma


def leaf_membership(labels: np.ndarray, leaf_of_point: np.ndarray, n_leaves: int, k: int) -> np.ndarray:
    """Share of each leaf's points in each cluster, (L, k) float32 (rows sum to 1)."""
    m = np.zeros((n_leaves, k), np.float32)
    np.add.at(m, (leaf_of_point, labels), 1.0)
    return m / np.maximum(m.sum(1, keepdims=True), 1.0)


def reassign(result: ReflectanceResult, point_ids: np.ndarray, cluster: int) -> ReflectanceResult:
    """Move points to ``cluster`` (an existing index, or K for a new cluster) and refit the
    affected clusters' alpha. Returns a new result; the input is unchanged."""
    labels = np.asarray(result.labels, np.int32).copy()
    ids = np.unique(np.asarray(point_ids, np.int64).ravel())
    if ids.size == 0:
        return result
    if ids.min() < 0 or ids.max() >= len(labels):
        raise ValueError(f"reassign: point_ids must lie in [0, {len(labels)}), got {ids.min()}..{ids.max()}")
    k_old = len(result.alpha)
    if not 0 <= int(cluster) <= k_old:
        raise ValueError(f"reassign: cluster={cluster} must be an existing cluster 0..{k_old - 1} or {k_old} (new)")
    affected = np.union1d(np.unique(labels[ids]), [int(cluster)])
    labels[ids] = int(cluster)
    k = max(k_old, int(cluster) + 1)
    n_leaves = result.leaf_sums.shape[0]
    memb = leaf_membership(labels, result.leaf_of_point, n_leaves, k)
    # Painted leaves keep the stage's pool weight: pooling those it left out whole reads
    # three-materials' rough lobe 16 % low after painting every point right (5.6 % kept).
    pool = result.leaf_pool if len(result.leaf_pool) else np.ones(n_leaves, np.float32)
    weights = pool_weights(memb, pool)[:, affected]
    leaf_diffuse = result.leaf_diffuse if len(result.leaf_diffuse) else None
    fit_cfg = result.fit_config()
    r = fit_clusters(result.leaf_sums, weights, fit_cfg, leaf_diffuse)
    ok, _ = cluster_ok(r)
    alpha, alpha_sigma = r["alpha"], r["alpha_sigma"]
    if result.alpha_fit == "shared" and len(result.cut_leaf_lo):
        lo, hi = np.asarray(result.cut_leaf_lo), np.asarray(result.cut_leaf_hi)
        cum = np.concatenate([np.zeros((1, weights.shape[1]), weights.dtype), np.cumsum(weights, 0)])
        node_w = cum[hi] - cum[lo]

        def node_sums(j: int) -> np.ndarray:
            held = np.flatnonzero(node_w[:, j] > 0)
            return range_sums(result.leaf_sums, lo[held], hi[held], weights[:, j])

        alpha, alpha_sigma = shared_alphas(alpha, alpha_sigma, ok, node_sums, result.shared_min_alpha, fit_cfg)

    def put(old: np.ndarray, new: np.ndarray) -> np.ndarray:
        # A new cluster (index k_old) is always among the affected, so every slot is set.
        out = np.zeros(k, np.asarray(old).dtype)
        out[:k_old] = old
        out[affected] = new.astype(out.dtype)
        return out

    messages = [f"cluster {c}: too few IR samples to refit alpha ({int(n)} entries); scan it from more angles"
                for c, n, good in zip(affected, r["n_samples"], ok) if not good]
    return dataclasses.replace(
        result, labels=labels, alpha=put(result.alpha, alpha),
        alpha_sigma=put(result.alpha_sigma, determined_sigma(alpha_sigma)), fit_rms=put(result.fit_rms, r["rms"]),
        n_samples=put(result.n_samples, r["n_samples"]), fit_ok=put(result.fit_ok, ok),
        rho_s_ir=put(result.rho_s_ir, r["rho_s"]), diffuse_ir=put(result.diffuse_ir, r["diffuse"]),
        messages=messages)
