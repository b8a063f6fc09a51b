"""The BRDF cut (paper §5.2): a tree of HBSABs over the points, a cut of reliable nodes,
k-means over their buffers, and Ward alpha per cluster.

The tree splits the points on the 6D vector (position / object size, normal * weight)
at the median along its principal axis, down to ``min_leaf`` points. Node ids are in
depth-first preorder and leaves are numbered left to right, so every node covers a
contiguous range of leaves (and of points in ``perm``). Only the leaves hold HBSABs,
updated as IR frames arrive; a node's buffer is the sum of its leaves', i.e. the
weighted average of its children's (eq. 3 kept as sums).

A node is reliable when it holds enough weight and its observed entries cover enough of
a broad synthetic highlight (a Ward lobe of ``broad_alpha`` above ``highlight_level`` of
its peak). The cut starts at the root; a node whose child is reliable is replaced by its
two children, until no node can be. k-means runs over the reliable cut nodes' buffers
with the diffuse level subtracted; unreliable cut nodes join their nearest centre by the
same L2 distance. Each cluster's pooled buffer is fitted for alpha (:mod:`.fit`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import hbsab, kmeans
from .fit import FitConfig, diffuse_level, fit_many


@dataclass(frozen=True)
class CutConfig:
    """Tree and reliability settings.

    min_leaf: smallest leaf (points); normal_weight: weight of the normal against the
    position (scaled to the object's size) in the split vector; w_entry: weight for an
    entry to count as observed; min_weight: total weight a reliable node needs;
    min_coverage: the share of the broad highlight region it must observe; restarts,
    iters: k-means seeds and Lloyd iterations of a fresh clustering; seed: its PRNG seed.
    """

    min_leaf: int = 32
    normal_weight: float = 1.0
    w_entry: float = 2.0
    min_weight: float = 200.0
    min_coverage: float = 0.5
    broad_alpha: float = 0.3
    highlight_level: float = 0.1
    restarts: int = 4
    iters: int = 25
    seed: int = 0

    def __post_init__(self):
        if int(self.min_leaf) < 1:
            raise ValueError(f"CutConfig.min_leaf={self.min_leaf}: must be >= 1")
        if not 0.0 < float(self.min_coverage) <= 1.0:
            raise ValueError(f"CutConfig.min_coverage={self.min_coverage}: must be in (0, 1]")


@dataclass
class CutTree:
    """The binary tree over N points with L leaves and n nodes (preorder ids, root 0).

    perm (N,): points in leaf order; leaf_of_point (N,); leaf_start (L + 1,) offsets of
    each leaf's points in perm; left, right (n,) children (-1 at leaves); leaf_lo,
    leaf_hi (n,) the node's leaf range; depth (n,); node_of_leaf (L,); centre (n, 3)
    mean position and mean_normal (n, 3) of each node's points.
    """

    perm: np.ndarray
    leaf_of_point: np.ndarray
    leaf_start: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf_lo: np.ndarray
    leaf_hi: np.ndarray
    depth: np.ndarray
    node_of_leaf: np.ndarray
    centre: np.ndarray
    mean_normal: np.ndarray

    @property
    def n_leaves(self) -> int:
        return len(self.node_of_leaf)

    @property
    def n_nodes(self) -> int:
        return len(self.left)


def build_tree(points: np.ndarray, normals: np.ndarray, cfg: CutConfig = CutConfig()) -> CutTree:
    """Split points (N, 3) with unit normals (N, 3) into a :class:`CutTree`."""
    P = np.asarray(points, np.float64)
    Nn = np.asarray(normals, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or Nn.shape != P.shape or len(P) == 0:
        raise ValueError(f"build_tree: points {P.shape} and normals {Nn.shape} must both be (N, 3), N > 0")
    if not (np.isfinite(P).all() and np.isfinite(Nn).all()):
        raise ValueError("build_tree: points and normals must be finite")
    size = max(float(np.linalg.norm(P.max(0) - P.min(0))), 1e-9)
    feat = np.concatenate([(P - P.mean(0)) / size, Nn * cfg.normal_weight], 1)
    m = int(cfg.min_leaf)

    left, right, lo, hi, depth, centre, nrm, leaves = [], [], [], [], [], [], [], []
    stack = [(np.arange(len(P)), -1, 0, 0)]  # (point ids, parent, side, depth)
    while stack:
        ids, parent, side, d = stack.pop()
        me = len(left)
        left.append(-1), right.append(-1), lo.append(0), hi.append(0), depth.append(d)
        centre.append(P[ids].mean(0)), nrm.append(Nn[ids].mean(0))
        if parent >= 0:
            (left if side == 0 else right)[parent] = me
        if len(ids) < 2 * m:
            lo[me] = len(leaves)
            leaves.append((me, ids))
            continue
        f = feat[ids] - feat[ids].mean(0)
        # Principal axis of the 6D vectors; the median split keeps the tree balanced.
        axis = np.linalg.eigh(f.T @ f)[1][:, -1]
        order = np.argsort(f @ axis, kind="stable")
        half = len(ids) // 2
        stack.append((ids[order[half:]], me, 1, d + 1))
        stack.append((ids[order[:half]], me, 0, d + 1))
    left, right = np.asarray(left, np.int32), np.asarray(right, np.int32)
    n = len(left)
    node_of_leaf = np.asarray([nd for nd, _ in leaves], np.int32)
    # Leaf ranges bottom-up: node ids are preorder, so children come after their parent.
    leaf_lo = np.zeros(n, np.int32)
    leaf_hi = np.zeros(n, np.int32)
    leaf_lo[node_of_leaf] = np.arange(len(leaves))
    leaf_hi[node_of_leaf] = np.arange(len(leaves)) + 1
    for nd in range(n - 1, -1, -1):
        if left[nd] >= 0:
            leaf_lo[nd], leaf_hi[nd] = leaf_lo[left[nd]], leaf_hi[right[nd]]
    perm = np.concatenate([ids for _, ids in leaves]).astype(np.int32)
    counts = np.asarray([len(ids) for _, ids in leaves])
    leaf_of_point = np.empty(len(P), np.int32)
    leaf_of_point[perm] = np.repeat(np.arange(len(leaves), dtype=np.int32), counts)
    return CutTree(perm, leaf_of_point, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                   left, right, leaf_lo, leaf_hi, np.asarray(depth, np.int32), node_of_leaf,
                   np.asarray(centre, np.float32), np.asarray(nrm, np.float32))


# ---------------------------------------------------------------- reliability and the cut

def highlight_region(res: int, broad_alpha: float, level: float) -> np.ndarray:
    """Weights (E,) of the synthetic broad highlight over the entries (0 outside its region)."""
    c = hbsab.square_to_hemi(jnp.asarray(hbsab.entry_centres(res)))[:, 2]
    c = np.clip(np.asarray(c, np.float64), 1e-6, 1.0)
    lobe = np.exp(-(1.0 - c * c) / (c * c) / broad_alpha**2)
    return np.where(lobe >= level, lobe, 0.0).astype(np.float32)


def node_weights(tree: CutTree, leaf_w: np.ndarray) -> np.ndarray:
    """Entry weights of every node (n, E) from the leaves' (L, E): sums of children."""
    out = np.zeros((tree.n_nodes, leaf_w.shape[1]), np.float32)
    out[tree.node_of_leaf] = leaf_w
    for d in range(int(tree.depth.max()) - 1, -1, -1):
        ids = np.flatnonzero((tree.depth == d) & (tree.left >= 0))
        out[ids] = out[tree.left[ids]] + out[tree.right[ids]]
    return out


def reliability(tree: CutTree, leaf_sums: np.ndarray, cfg: CutConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per node: reliable (n,) bool and highlight coverage (n,) in [0, 1]."""
    res = int(round(leaf_sums.shape[1] ** 0.5))
    w = node_weights(tree, leaf_sums[:, :, hbsab.W])
    region = highlight_region(res, cfg.broad_alpha, cfg.highlight_level)
    cover = ((w > cfg.w_entry) @ region) / max(float(region.sum()), 1e-30)
    return (w.sum(1) >= cfg.min_weight) & (cover >= cfg.min_coverage), cover


def cut_nodes(tree: CutTree, reliable: np.ndarray) -> np.ndarray:
    """The refined cut: node ids (C,) in leaf order, a partition of the leaves."""
    inner = tree.left >= 0
    expand = inner.copy()
    expand[inner] = reliable[tree.left[inner]] | reliable[tree.right[inner]]
    reach = np.zeros(tree.n_nodes, bool)
    reach[0] = True
    for nd in range(tree.n_nodes):  # preorder: a parent is settled before its children
        if reach[nd] and expand[nd]:
            reach[tree.left[nd]] = reach[tree.right[nd]] = True
    cut = np.flatnonzero(reach & ~expand)
    return cut[np.argsort(tree.leaf_lo[cut])]


# ---------------------------------------------------------------- clustering

@dataclass
class Clusters:
    """One clustering of the points and its fits.

    labels (N,) int32 per point; leaf_label (L,); k clusters; alpha, alpha_sigma, rms,
    rho_s, diffuse (k,) float32; n_samples (k,) int64; ok (k,) bool (the fit ran and
    holds); centres, centre_mask (k, E) the k-means centres; cut (C,) node ids and
    cut_reliable (C,) bool; messages for the user.
    """

    labels: np.ndarray
    leaf_label: np.ndarray
    k: int
    alpha: np.ndarray
    alpha_sigma: np.ndarray
    rms: np.ndarray
    rho_s: np.ndarray
    diffuse: np.ndarray
    n_samples: np.ndarray
    ok: np.ndarray
    centres: np.ndarray
    centre_mask: np.ndarray
    cut: np.ndarray
    cut_reliable: np.ndarray
    messages: list[str] = field(default_factory=list)


def _pad(n: int) -> int:
    return max(8, 1 << int(np.ceil(np.log2(max(n, 1)))))


def features(sums: np.ndarray, cfg: CutConfig, fit_cfg: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """Clustering features of buffers (n, E, NCH): diffuse-subtracted averages x and weights wx, (n, E)."""
    a = hbsab.averages(jnp.asarray(sums))
    mask = a["w"] > cfg.w_entry
    # A fitted diffuse is per cluster; per node the robust percentile stands in for it.
    dcfg = fit_cfg if fit_cfg.diffuse != "fit" else FitConfig(diffuse="percentile", percentile=fit_cfg.percentile)
    d = jax.vmap(lambda v, m: diffuse_level(v, m, dcfg))(a["v"], mask)
    x = jnp.where(mask, a["v"] - d[:, None], 0.0)
    return np.asarray(x), np.asarray(jnp.where(mask, a["w"], 0.0))


def cluster_sums(leaf_sums: np.ndarray, leaf_weights: np.ndarray) -> np.ndarray:
    """Pooled buffers (K, E, NCH) of clusters from leaf membership weights (L, K) (1 = whole leaf)."""
    L, E, C = leaf_sums.shape
    flat = leaf_sums.reshape(L, E * C)
    out = np.zeros((leaf_weights.shape[1], E * C), np.float32)
    for k in range(leaf_weights.shape[1]):
        nz = np.flatnonzero(leaf_weights[:, k] > 0)
        if len(nz):
            out[k] = leaf_weights[nz, k] @ flat[nz]
    return out.reshape(-1, E, C)


def fit_clusters(leaf_sums: np.ndarray, leaf_weights: np.ndarray, fit_cfg: FitConfig) -> dict[str, np.ndarray]:
    """Ward fits (each (K,)) of the clusters' pooled buffers."""
    r = fit_many(jnp.asarray(cluster_sums(leaf_sums, leaf_weights)), fit_cfg)
    return {k: np.asarray(v) for k, v in r.items()}


def _where(tree: CutTree, nodes: np.ndarray) -> str:
    c = tree.centre[nodes].mean(0)
    n = tree.mean_normal[nodes].mean(0)
    n = n / max(float(np.linalg.norm(n)), 1e-9)
    return (f"around ({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f}) m, facing ({n[0]:+.2f}, {n[1]:+.2f}, {n[2]:+.2f})")


def _match(prev: np.ndarray, new: np.ndarray, k: int, weight: np.ndarray) -> np.ndarray:
    """A permutation perm (k,) of new labels that best overlaps the previous ones (greedy)."""
    kp = int(prev.max()) + 1 if len(prev) else 0
    ov = np.zeros((k, max(kp, k)))
    np.add.at(ov, (new, np.clip(prev, 0, None)), weight)
    ov = ov[:, :k]  # labels beyond the new k cannot be kept
    perm = -np.ones(k, np.int64)
    taken = set()
    for _ in range(k):
        i, j = np.unravel_index(np.argmax(ov), ov.shape)
        if ov[i, j] <= 0:
            break
        perm[i] = j
        taken.add(j)
        ov[i, :] = -1
        ov[:, j] = -1
    free = [j for j in range(k) if j not in taken]
    perm[perm < 0] = free[: int((perm < 0).sum())]
    return perm


def refresh(tree: CutTree, leaf_sums: np.ndarray, k_wanted: int, cfg: CutConfig = CutConfig(),
            fit_cfg: FitConfig = FitConfig(), prev: Clusters | None = None, restart: bool = False) -> Clusters:
    """Cut, cluster and fit from the leaves' buffers (L, E, NCH).

    Warm-starts k-means from ``prev``'s centres when it has the same k (unless
    ``restart``) and keeps its label colours where the clusters overlap.
    """
    messages: list[str] = []
    reliable, _ = reliability(tree, leaf_sums, cfg)
    cut = cut_nodes(tree, reliable)
    rel = reliable[cut]
    cut_sums = np.add.reduceat(leaf_sums, tree.leaf_lo[cut], axis=0)
    x, wx = features(cut_sums, cfg, fit_cfg)
    n_rel = int(rel.sum())
    k = min(int(k_wanted), n_rel)
    if n_rel == 0:
        worst = cut[np.argmax(tree.leaf_hi[cut] - tree.leaf_lo[cut])]
        messages.append("no region has enough IR samples for clustering yet: keep scanning, "
                        f"e.g. the region {_where(tree, np.array([worst]))}")
        k = 1
    elif k < k_wanted:
        messages.append(f"only {n_rel} region(s) have reliable IR samples: using {k} cluster(s) "
                        f"instead of {k_wanted}; scan more to support more")

    n_cut = len(cut)
    cap = _pad(n_cut)
    xp = np.zeros((cap, x.shape[1]), np.float32)
    wp = np.zeros_like(xp)
    xp[:n_cut], wp[:n_cut] = x, wx
    validp = np.zeros(cap, bool)
    validp[:n_cut] = rel
    if n_rel == 0:
        lab = np.zeros(n_cut, np.int64)
        c = np.zeros((1, x.shape[1]), np.float32)
        m = np.zeros_like(c)
    else:
        if prev is not None and prev.k == k and not restart:
            lab_r, c, m, _ = kmeans.kmeans_from(jnp.asarray(xp), jnp.asarray(wp), jnp.asarray(validp),
                                                jnp.asarray(prev.centres), jnp.asarray(prev.centre_mask))
        else:
            lab_r, c, m = kmeans.kmeans(jnp.asarray(xp), jnp.asarray(wp), jnp.asarray(validp),
                                        jax.random.PRNGKey(cfg.seed), k=k, restarts=cfg.restarts, iters=cfg.iters)
        lab_u, dist = kmeans.assign(jnp.asarray(xp), jnp.asarray(wp), c, m)
        lab = np.where(rel, np.asarray(lab_r)[:n_cut], np.asarray(lab_u)[:n_cut])
        c, m = np.asarray(c), np.asarray(m)
        # Unreliable nodes that share no entry with any centre take the label of the
        # nearest reliable node in space and orientation.
        lost = ~rel & (np.asarray(dist)[:n_cut] >= 1e29)
        if lost.any():
            rid = cut[rel]
            f_r = np.concatenate([tree.centre[rid], tree.mean_normal[rid] * 0.05], 1)
            f_l = np.concatenate([tree.centre[cut[lost]], tree.mean_normal[cut[lost]] * 0.05], 1)
            near = np.argmin(((f_l[:, None] - f_r[None]) ** 2).sum(-1), 1)
            lab[lost] = lab[rel][near]

    leaf_label = np.repeat(lab, tree.leaf_hi[cut] - tree.leaf_lo[cut]).astype(np.int32)
    if prev is not None and n_rel > 0:
        perm = _match(prev.leaf_label, leaf_label, k, np.diff(tree.leaf_start).astype(np.float64))
        inv = np.argsort(perm)
        leaf_label = perm[leaf_label].astype(np.int32)
        c, m = c[inv], m[inv]
    onehot = np.eye(k, dtype=np.float32)[leaf_label]
    r = fit_clusters(leaf_sums, onehot, fit_cfg)
    ok = r["ok"].astype(bool) & (n_rel > 0)
    for j in np.flatnonzero(~ok):
        nodes = cut[leaf_label[tree.leaf_lo[cut]] == j]
        if len(nodes) and n_rel > 0:
            messages.append(f"cluster {j}: too few IR samples to fit alpha ({int(r['n_samples'][j])} entries); "
                            f"scan the region {_where(tree, nodes)} from more directions")
    return Clusters(labels=leaf_label[tree.leaf_of_point], leaf_label=leaf_label, k=k,
                    alpha=r["alpha"].astype(np.float32), alpha_sigma=r["alpha_sigma"].astype(np.float32),
                    rms=r["rms"].astype(np.float32), rho_s=r["rho_s"].astype(np.float32),
                    diffuse=r["diffuse"].astype(np.float32), n_samples=r["n_samples"].astype(np.int64),
                    ok=ok, centres=c, centre_mask=m, cut=cut.astype(np.int32), cut_reliable=rel,
                    messages=messages)
