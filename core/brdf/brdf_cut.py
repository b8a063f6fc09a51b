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
from functools import lru_cache, partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import hbsab, kmeans, potts
from .fit import ALPHA_MIN, FitConfig, cluster_ok, diffuse_level, fit_batch, fit_many, fit_many_from, fit_shared_alpha
from .nearest import nearest
from .ward import ward_retro


@dataclass(frozen=True)
class CutConfig:
    """Tree and reliability settings.

    min_leaf: smallest leaf (points); normal_weight: weight of the normal against the
    position (scaled to the object's size) in the split vector; w_entry: weight for an
    entry to count as observed; min_weight: total weight a reliable node needs;
    min_coverage: the share of the broad highlight region it must observe; features:
    what k-means compares, "buffer" (the paper: the nodes' HBSABs less their diffuse
    level, L2) or "fit" (each node's own Ward fit, (log alpha, rho_weight * log rho_s):
    robust to nodes observing different parts of the square); pool_diffuse: subtract
    each node's own diffuse level before pooling a cluster's buffers (diffuse albedo varies
    within a cluster, and an uneven pedestal reads as a broader lobe); unreliable: how
    unreliable cut nodes are labelled, "buffer" (the paper: nearest centre by L2 between
    HBSABs), "nearest" (each of their leaves takes the inverse-distance weighted
    majority label of its ``vote`` nearest leaves of reliable nodes: a large unreliable
    node, never seen near its highlight, can straddle materials) or "profile" (needs fit
    features: unreliable nodes are split into units of at most ``unit_points`` points;
    a unit whose own samples tell the clusters' lobes apart, the second-best lobe fitting
    worse by ``confident_chi`` in chi-square units of the best one's residual, and its
    buffer holding an entry within ``profile_max_deg`` of its normal
    (:func:`.hbsab.closest_half_angle_deg`; 90: any), takes the best; the other units vote
    as with "nearest", from reliable and confident leaves);
    pool: which nodes' buffers a cluster's fit pools, "all" or "reliable"
    (unreliable nodes add little highlight and may be mislabelled; with fit features also
    reliable nodes farther than pool_tol from their centre, which straddle materials);
    alpha_fit: how a cluster's alpha is fitted, "pooled" (its pooled buffer's fit) or
    "shared" (one alpha for its pooled cut nodes, each with its own scale and diffuse
    level, :func:`.fit.fit_shared_alpha`; for clusters whose pooled alpha is at least
    shared_min_alpha: a lobe about as narrow as an entry is resolved by the pooled
    buffer, and each node alone reads it broad; in a refresh with ``restart`` only, the
    stage's last: it adds 45-60 ms to a 60-70 ms refresh on the saved full sessions, and
    about 1.5 s of compiling per new power of two of pooled nodes, so the live refreshes
    show the pooled alpha);
    smooth: the Potts weight of a label change between neighbouring leaves
    (:mod:`.potts`; 0: off), applied in the stage's last refresh only, after the fits: the
    leaves the fits pool keep their labels, so the alphas stay as fitted; smooth_keep: the
    cost, in chi-square units, of a leaf leaving the cut's label; smooth_min_chi: a leaf's
    own samples count where they tell its best lobe from the next by at least this;
    smooth_band: how far (relative) a leaf's lobe may stray from its cluster's alpha
    (:func:`leaf_chi`);
    smooth_neighbours: the leaves each leaf is joined to;
    restarts, iters:
    k-means seeds and Lloyd iterations of a fresh clustering; seed: its PRNG seed. With 4
    restarts fig7 seed 1's clusters depended on the seed (two minima of nearly the same
    cost); 16 and 64 find the same lowest one on every saved full session (15 ms at 256
    cut nodes, against 6 ms).
    """

    min_leaf: int = 32
    normal_weight: float = 1.0
    w_entry: float = 2.0
    min_weight: float = 200.0
    min_coverage: float = 0.4
    broad_alpha: float = 0.3
    highlight_level: float = 0.1
    features: str = "fit"
    rho_weight: float = 0.25
    pool_diffuse: bool = True
    unreliable: str = "profile"
    unit_points: int = 400
    confident_chi: float = 20.0
    profile_max_deg: float = 90.0
    pool: str = "reliable"
    pool_tol: float = 0.2
    alpha_fit: str = "shared"
    shared_min_alpha: float = 0.06
    vote: int = 12
    smooth: float = 8.0
    smooth_keep: float = 1.0
    smooth_min_chi: float = 1.0
    smooth_neighbours: int = 8
    smooth_band: float = 0.2
    restarts: int = 16
    iters: int = 25
    seed: int = 0

    def __post_init__(self):
        if int(self.min_leaf) < 1:
            raise ValueError(f"CutConfig.min_leaf={self.min_leaf}: must be >= 1")
        if self.unreliable not in ("buffer", "nearest", "profile"):
            raise ValueError(f"CutConfig.unreliable={self.unreliable!r}: must be 'buffer', 'nearest' or 'profile'")
        if self.unreliable == "profile" and self.features != "fit":
            raise ValueError("CutConfig.unreliable='profile' compares the clusters' fitted lobes: it needs features='fit'")
        if self.pool not in ("all", "reliable"):
            raise ValueError(f"CutConfig.pool={self.pool!r}: must be 'all' or 'reliable'")
        if self.alpha_fit not in ("pooled", "shared"):
            raise ValueError(f"CutConfig.alpha_fit={self.alpha_fit!r}: must be 'pooled' or 'shared'")
        if self.features not in ("buffer", "fit"):
            raise ValueError(f"CutConfig.features={self.features!r}: must be 'buffer' or 'fit'")
        for name in ("smooth", "smooth_keep", "smooth_min_chi", "smooth_band"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"CutConfig.{name}={getattr(self, name)}: must be >= 0")
        if int(self.smooth_neighbours) < 1:
            raise ValueError(f"CutConfig.smooth_neighbours={self.smooth_neighbours}: must be >= 1")
        if not 0.0 < float(self.profile_max_deg) <= 90.0:
            raise ValueError(f"CutConfig.profile_max_deg={self.profile_max_deg}: must be in (0, 90] degrees")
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

@lru_cache(maxsize=8)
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
    """Per node: reliable (n,) bool and highlight coverage (n,) in [0, 1].

    Only the entries inside the highlight region and each leaf's total weight are summed
    up the tree (an eighth of the buffers' weights at the default settings).
    """
    res = int(round(leaf_sums.shape[1] ** 0.5))
    region = highlight_region(res, cfg.broad_alpha, cfg.highlight_level)
    inside = np.flatnonzero(region > 0)
    lw = leaf_sums[:, :, hbsab.W]
    w = node_weights(tree, np.concatenate([lw[:, inside], lw.sum(1, keepdims=True)], 1))
    cover = ((w[:, :-1] > cfg.w_entry).astype(np.float32) @ region[inside]) / max(float(region.sum()), 1e-30)
    return (w[:, -1] >= cfg.min_weight) & (cover >= cfg.min_coverage), cover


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


def split_units(tree: CutTree, nodes: np.ndarray, max_points: int) -> np.ndarray:
    """Each node (n,) replaced by its largest descendants holding at most max_points points
    (a leaf at worst): node ids (U,) in leaf order, covering the same leaves."""
    size = tree.leaf_start[tree.leaf_hi] - tree.leaf_start[tree.leaf_lo]
    out, todo = [], list(np.asarray(nodes, np.int64))
    while todo:
        nd = todo.pop()
        if size[nd] <= max_points or tree.left[nd] < 0:
            out.append(nd)
        else:
            todo += [tree.left[nd], tree.right[nd]]
    out = np.asarray(out, np.int64)
    return out[np.argsort(tree.leaf_lo[out])]


# ---------------------------------------------------------------- clustering

@dataclass
class Clusters:
    """One clustering of the points and its fits.

    labels (N,) int32 per point; leaf_label (L,); k clusters; alpha, alpha_sigma, rms,
    rho_s, diffuse (k,) float32; n_samples (k,) int64; ok (k,) bool (the fit ran and
    holds); centres, centre_mask (k, F) the k-means centres; cut (C,) node ids and
    cut_reliable (C,) bool; leaf_diffuse (L,) the diffuse level taken out of each leaf
    before pooling (None: not taken out); leaf_pool (L,) the weight each leaf's buffer has
    in its cluster's fit; cut_fit (C, 3) each cut node's quick fit (alpha, rho_s, diffuse),
    NaN where it has none, which the next refresh starts from; messages for the user.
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
    leaf_diffuse: np.ndarray | None = None
    leaf_pool: np.ndarray | None = None
    cut_fit: np.ndarray | None = None
    messages: list[str] = field(default_factory=list)


def range_sums(leaf_sums: np.ndarray, lo: np.ndarray, hi: np.ndarray, leaf_w: np.ndarray | None = None
               ) -> np.ndarray:
    """Sums (n, E, NCH) of the leaf buffers (L, E, NCH) over the leaf ranges lo..hi-1 (n,),
    one contiguous slab each (a cut's nodes), in a single pass over the buffers; each leaf
    weighted by leaf_w (L,) when given."""
    out = np.empty((len(lo),) + leaf_sums.shape[1:], np.float32)
    for j, (a, b) in enumerate(zip(lo, hi)):
        if leaf_w is None:
            leaf_sums[a:b].sum(0, out=out[j])
        else:
            out[j] = np.tensordot(leaf_w[a:b], leaf_sums[a:b], 1)
    return out


def _pad(n: int) -> int:
    return max(8, 1 << int(np.ceil(np.log2(max(n, 1)))))


NODE_CHUNK = 16
WARM_ITERS = 5   # LM steps of a node refit from its last solution (a cold fit: a grid of 24, then 15)


def node_fits(sums: np.ndarray, fit_cfg: FitConfig, start: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Each buffer's own quick Ward fit (2x2 subsamples, fewer iterations), in fixed chunks so
    that a growing cut never recompiles. sums (n, E, NCH) -> arrays (n,).

    start (n, 3): (alpha, rho_s, diffuse) of an earlier fit of the same node, NaN where there
    is none. Those rows skip the start grid and take WARM_ITERS steps from it: between two
    refreshes a node's buffer gains a second of samples, and its fit moves little.
    """
    cfg = FitConfig(**{**fit_cfg.__dict__, "subsamples": 2, "iters": 15, "grid": 24, "min_entries": 8})
    warm_cfg = FitConfig(**{**cfg.__dict__, "iters": WARM_ITERS})
    n = len(sums)
    warm = np.zeros(n, bool) if start is None else np.all(np.isfinite(start), 1)
    parts = []
    for rows, started in ((np.flatnonzero(~warm), False), (np.flatnonzero(warm), True)):
        for s0 in range(0, len(rows), NODE_CHUNK):
            r_ = rows[s0:s0 + NODE_CHUNK]
            chunk = np.zeros((NODE_CHUNK,) + sums.shape[1:], np.float32)
            chunk[:len(r_)] = sums[r_]
            if started:
                st = np.zeros((NODE_CHUNK, 3), np.float32)
                st[:len(r_)] = start[r_]
                got = fit_many_from(jnp.asarray(chunk), jnp.asarray(st), warm_cfg)
            else:
                got = fit_many(jnp.asarray(chunk), cfg)
            # Read back after the loop: jax dispatches asynchronously, so the next chunk is
            # assembled while this one is fitted.
            parts.append((r_, got))
    if not parts:
        raise ValueError("node_fits: no buffers to fit")
    out = {k: np.zeros(n, v.dtype) for k, v in parts[0][1].items()}
    for r_, got in parts:
        for k, v in got.items():
            out[k][r_] = np.asarray(v)[:len(r_)]
    return out


def _padded(a: np.ndarray, cap: int) -> np.ndarray:
    """a (n, ...) with zero rows appended up to cap: jitted calls see few shapes as the cut grows."""
    out = np.zeros((cap,) + a.shape[1:], a.dtype)
    out[:len(a)] = a
    return out


@partial(jax.jit, static_argnames=("w_entry", "sat_tol"))
def _spec_buffers(sums: jnp.ndarray, diffuse: jnp.ndarray, w_entry: float, sat_tol: float):
    a = hbsab.averages(sums)
    mask = (a["w"] > w_entry) & (a["sat"] <= sat_tol)
    return jnp.where(mask, a["v"] - diffuse[:, None], 0.0), jnp.where(mask, a["w"], 0.0)


def spec_buffers(sums: np.ndarray, diffuse: np.ndarray, cfg: CutConfig, fit_cfg: FitConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Buffers (n, E, NCH) less their diffuse levels (n,): averages x and weights wx, (n, E)."""
    n, cap = len(sums), _pad(len(sums))
    x, wx = _spec_buffers(jnp.asarray(_padded(sums, cap)), jnp.asarray(_padded(diffuse, cap)),
                          float(cfg.w_entry), float(fit_cfg.sat_tol))
    return np.asarray(x)[:n], np.asarray(wx)[:n]


@partial(jax.jit, static_argnames=("w_entry", "sat_tol", "percentile"))
def _percentile_diffuse(sums: jnp.ndarray, w_entry: float, sat_tol: float, percentile: float) -> jnp.ndarray:
    a = hbsab.averages(sums)
    mask = (a["w"] > w_entry) & (a["sat"] <= sat_tol)
    pcfg = FitConfig(diffuse="percentile", percentile=percentile)
    return jax.vmap(lambda v, m: diffuse_level(v, m, pcfg))(a["v"], mask)


def node_diffuse(sums: np.ndarray, nf: dict[str, np.ndarray], cfg: CutConfig, fit_cfg: FitConfig) -> np.ndarray:
    """Each node's diffuse level (n,): its fit's where that holds, else the robust percentile."""
    out = np.asarray(nf["diffuse"], np.float32).copy()
    todo = np.flatnonzero(~nf["ok"].astype(bool))
    if len(todo):
        pad = _padded(sums[todo], _pad(len(todo)))
        out[todo] = np.asarray(_percentile_diffuse(jnp.asarray(pad), float(cfg.w_entry), float(fit_cfg.sat_tol),
                                                   float(fit_cfg.percentile)))[:len(todo)]
    return out


def cluster_sums(leaf_sums: np.ndarray, leaf_weights: np.ndarray, leaf_diffuse: np.ndarray | None = None
                 ) -> np.ndarray:
    """Pooled buffers (K, E, NCH) of clusters from leaf membership weights (L, K) (1 = whole
    leaf), each leaf's diffuse level (L,) taken out first when given. The "leaves" may be
    any buffers that partition them, e.g. the cut's nodes."""
    L, E, C = leaf_sums.shape
    out = np.zeros((leaf_weights.shape[1], E, C), np.float32)
    for k in range(leaf_weights.shape[1]):
        nz = np.flatnonzero(leaf_weights[:, k] > 0)
        if len(nz):
            out[k] = np.tensordot(leaf_weights[nz, k], leaf_sums[nz], 1)
            if leaf_diffuse is not None:
                for sum_v, sum_w in ((hbsab.WV, hbsab.W), (hbsab.WSV, hbsab.WS)):
                    out[k, :, sum_v] -= np.tensordot(leaf_weights[nz, k] * leaf_diffuse[nz],
                                                     leaf_sums[nz, :, sum_w], 1)
    return out


def pool_weights(member: np.ndarray, leaf_pool: np.ndarray) -> np.ndarray:
    """Leaf weights (L, k) for :func:`cluster_sums` from each leaf's share in each cluster
    (L, k): that share times the leaf's pool weight (L,); a cluster with no pooled leaf falls
    back to all its leaves."""
    w = member * leaf_pool[:, None]
    empty = w.sum(0) == 0
    w[:, empty] = member[:, empty]
    return w


def fit_clusters(leaf_sums: np.ndarray, leaf_weights: np.ndarray, fit_cfg: FitConfig,
                 leaf_diffuse: np.ndarray | None = None, start: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Ward fits (each (K,)) of the clusters' pooled buffers. With per-leaf diffuse levels
    taken out, the fit's own diffuse is a free residual offset. start (K, 3): (alpha, rho_s,
    diffuse) of the same clusters' last fits, from which WARM_ITERS steps replace the start
    grid (a cold fit of four clusters: 10.5 ms; from a start 5 % off: 4.0 ms, the same alphas)."""
    cfg = fit_cfg if leaf_diffuse is None else FitConfig(**{**fit_cfg.__dict__, "diffuse": "fit"})
    sums = cluster_sums(leaf_sums, leaf_weights, leaf_diffuse)
    if start is None:
        return fit_batch(sums, cfg)
    return fit_batch(sums, FitConfig(**{**cfg.__dict__, "iters": WARM_ITERS}), start)


def shared_alphas(alpha: np.ndarray, alpha_sigma: np.ndarray, ok: np.ndarray,
                  node_sums: Callable[[int], np.ndarray], min_alpha: float, fit_cfg: FitConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The clusters' alphas and sigmas (k,) with each holding pooled fit at or above
    ``min_alpha`` (``CutConfig.shared_min_alpha``) replaced by the shared fit over its nodes' buffers,
    ``node_sums(j)`` (n, E, NCH) (:func:`.fit.fit_shared_alpha`, started from the pooled
    alpha); a shared fit whose cost does not curve keeps the pooled one."""
    alpha, alpha_sigma = alpha.astype(np.float32), alpha_sigma.astype(np.float32)
    for j in np.flatnonzero(ok & (alpha >= min_alpha)):
        a, sigma = fit_shared_alpha(node_sums(int(j)), float(alpha[j]), fit_cfg)
        if np.isfinite(sigma):
            alpha[j], alpha_sigma[j] = a, sigma
    return alpha, alpha_sigma


@partial(jax.jit, static_argnames=("res", "subsamples"))
def _entry_lobes(log_alpha: jnp.ndarray, log_rho: jnp.ndarray, res: int, subsamples: int) -> jnp.ndarray:
    h = hbsab.entry_subsamples(jnp.asarray(hbsab.entry_centres(res)), subsamples, res)   # (E, s^2, 3)
    return jnp.exp(log_rho)[:, None] * ward_retro(jnp.exp(log_alpha)[:, None, None], h[None]).mean(-1)


def entry_lobes(log_alpha: np.ndarray, log_rho: np.ndarray, res: int, subsamples: int) -> np.ndarray:
    """The HBSAB (K, E) of Ward lobes rho_s f(alpha; h, h), each entry's the mean over a
    subsamples^2 grid spanning it (as :func:`.fit.samples` models an entry): a lobe about as
    narrow as an entry, point-sampled at the centres, is sharper than its entries' averages
    (alpha 0.05 data then fit a lobe 15 % broader better than their own)."""
    k, step = len(log_alpha), kmeans.KMAX   # padded to KMAX lobes a call: one compiled shape
    got = [np.asarray(_entry_lobes(kmeans._padk(log_alpha[a:a + step]), kmeans._padk(log_rho[a:a + step]),
                                   res, int(subsamples)), np.float32)[:min(step, k - a)] for a in range(0, k, step)]
    return np.concatenate(got) if got else np.zeros((0, res * res), np.float32)


def lobe_chi(sums: np.ndarray, alpha: np.ndarray, fit_cfg: FitConfig, w_entry: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """How much worse each of K Ward lobes alpha (K,) explains each buffer (U, E, NCH) than
    the best of them, each lobe with its own free diffuse level and scale (weighted least
    squares, scale >= 0): chi (U, K), in units of the best fit's residual variance per entry
    (a chi-square difference; 0 for the best), and the samples per buffer n (U,).

    The lobes are averaged over each entry around its centre (``entry_lobes``), the same for
    every buffer, so every sum is a (U, E) x (E, K) product: 20x cheaper than around each
    entry's sample centroid, and the buffers this labels see lobes' tails, where a lobe
    varies slowly across an entry.

    Entries holding any clipped sample are left out: the average of the rest is low (the
    brightest samples are missing), and a closed form has no place for a bound. Left in (up to
    ``sat_tol``), they made lobes read broad: on the saved Fig. 7 session, units near their
    highlight of true alpha 0.12 took the 0.14 lobe 2.2x as often as their own.
    """
    k = len(alpha)
    sums = np.asarray(sums, np.float64)
    res = int(round(sums.shape[1] ** 0.5))
    W = sums[..., hbsab.W]
    inv = np.where(W > 0, 1.0 / np.where(W > 0, W, 1.0), 0.0)
    v = sums[..., hbsab.WV] * inv
    w = np.where((W > w_entry) & (sums[..., hbsab.WS] <= 0), W, 0.0)
    wq = w * (np.where(W > 0, sums[..., hbsab.WQ] * inv, 1.0) if fit_cfg.bistatic else 1.0)
    q = np.where(w > 0, wq / np.where(w > 0, w, 1.0), 1.0)
    f = entry_lobes(np.log(np.asarray(alpha, np.float32)), np.zeros(k, np.float32), res,
                    fit_cfg.subsamples).astype(np.float64).T
    s1, sv, svv = w.sum(1), (w * v).sum(1), (w * v * v).sum(1)
    sf, sff, sfv = wq @ f, (wq * q) @ (f * f), (wq * v) @ f                       # (U, K)
    det = s1[:, None] * sff - sf * sf
    ok = det > 1e-12 * np.maximum(s1[:, None] * sff, 1e-300)
    rho = np.maximum(np.where(ok, (s1[:, None] * sfv - sf * sv[:, None]) / np.where(ok, det, 1.0), 0.0), 0.0)
    d = (sv[:, None] - rho * sf) / np.maximum(s1, 1e-12)[:, None]
    ssr = np.maximum(svv[:, None] - 2 * d * sv[:, None] - 2 * rho * sfv + d * d * s1[:, None]
                     + 2 * d * rho * sf + rho * rho * sff, 0.0)
    n = (w > 0).sum(1)
    best = ssr.min(1)
    return (ssr - best[:, None]) / np.maximum(best / np.maximum(n - 2, 1), 1e-30)[:, None], n


BAND_STEPS = 5   # alphas per cluster in :func:`leaf_chi`'s band


def leaf_chi(leaf_sums: np.ndarray, alpha: np.ndarray, fit_cfg: FitConfig, w_entry: float, band: float = 0.0,
             block: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lobe_chi` (L, K), (L,) of every leaf (L, E, NCH), where cluster k's cost is its
    best over BAND_STEPS alphas from alpha_k / (1 + band) to alpha_k (1 + band), spaced
    evenly in log alpha: a leaf's samples then prefer a cluster only where its lobe differs
    from the others' by more than a leaf's own reading of alpha may (a leaf alone reads a
    narrow lobe broad). ``block`` leaves at a time: the float64 copy of 100,000 points'
    leaves would be 180 MB at once."""
    k = len(alpha)
    steps = BAND_STEPS if band > 0 else 1
    scale = np.exp(np.linspace(-1.0, 1.0, steps) * np.log1p(band))
    grid = (np.asarray(alpha, np.float64)[None] * scale[:, None]).ravel()
    chi, n = [], []
    for a in range(0, len(leaf_sums), block):
        c, m = lobe_chi(leaf_sums[a:a + block], grid, fit_cfg, w_entry)
        c = c.reshape(len(c), steps, k).min(1)
        chi.append(c - c.min(1, keepdims=True))
        n.append(m)
    return np.concatenate(chi), np.concatenate(n)


def profile_labels(sums: np.ndarray, alpha: np.ndarray, fit_cfg: FitConfig, w_entry: float,
                   max_deg: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """Which of K Ward lobes alpha (K,) explains each buffer (U, E, NCH) best (:func:`lobe_chi`).

    Returns labels (U,) and confidence (U,): how much worse the second-best lobe fits, in
    units of the best fit's residual variance per entry (0 when the samples cannot tell
    the lobes apart, or when no entry of the buffer lies within ``max_deg`` of its normal;
    inf with one lobe). A buffer of a lobe's far tail alone is flat: once the emitter's
    speckle is divided out, small trends in it (a pedestal, albedo texture) read as a
    confident lobe (docs/reflectometry.md, "The emitter's gain map").
    """
    chi, n = lobe_chi(sums, alpha, fit_cfg, w_entry)
    conf = np.sort(chi, 1)[:, 1] if len(alpha) > 1 else np.full(len(chi), np.inf)
    seen = (n > 2) & ((hbsab.closest_half_angle_deg(sums, w_entry) <= max_deg) if max_deg < 90.0 else True)
    return chi.argmin(1), np.where(seen, conf, 0.0)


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


def _previous_fits(tree: CutTree, prev: Clusters | None, nodes: np.ndarray) -> np.ndarray | None:
    """Starts (n, 3) for the quick fits of nodes (n,): the fit ``prev`` holds for the node of
    its cut that holds each node's first leaf (the node itself, its ancestor before the cut
    was refined, or a part of it), NaN where that one has none. Cuts partition the leaves in
    leaf order, so that node is found by bisection."""
    if prev is None or prev.cut_fit is None or not len(prev.cut):
        return None
    pos = np.searchsorted(tree.leaf_lo[prev.cut], tree.leaf_lo[nodes], side="right") - 1
    return prev.cut_fit[np.clip(pos, 0, len(prev.cut) - 1)].astype(np.float32)


def smooth_labels(tree: CutTree, leaf_sums: np.ndarray, leaf_label: np.ndarray, leaf_pool: np.ndarray,
                  alpha: np.ndarray, ok: np.ndarray, cfg: CutConfig, fit_cfg: FitConfig) -> np.ndarray:
    """The leaves' labels (L,) after :mod:`.potts` smoothing, from the cut's (L,), the
    leaves' pool weights (L,) and the clusters' alphas and fit_ok (k,). The fits stay as
    they are: pooled leaves keep their labels, and so do the members of a cluster that is
    unfitted or pools no leaf (its fit fell back to all its members, :func:`pool_weights`);
    no leaf joins one."""
    k = len(alpha)
    pooled = np.zeros(k, bool)
    pooled[np.unique(leaf_label[leaf_pool > 0])] = True
    allowed = np.asarray(ok, bool) & pooled
    fixed = (leaf_pool > 0) | ~allowed[leaf_label]
    chi, n = leaf_chi(leaf_sums, np.maximum(alpha, ALPHA_MIN), fit_cfg, cfg.w_entry, cfg.smooth_band)
    D = potts.costs(chi, n, leaf_label, fixed, allowed, cfg.smooth_keep, cfg.smooth_min_chi)
    edges = potts.leaf_edges(tree.centre[tree.node_of_leaf], cfg.smooth_neighbours)
    return potts.solve(D, edges, cfg.smooth).astype(np.int32)


def refresh(tree: CutTree, leaf_sums: np.ndarray, k_wanted: int, cfg: CutConfig = CutConfig(),
            fit_cfg: FitConfig = FitConfig(), prev: Clusters | None = None, restart: bool = False,
            last: bool = False) -> Clusters:
    """Cut, cluster and fit from the leaves' buffers (L, E, NCH).

    Warm-starts k-means from ``prev``'s centres when it has the same k, and the quick fits
    of the nodes that were in its cut from theirs (unless ``restart``: then every fit starts
    cold, so the result depends on the buffers alone, and the clusters' alphas are the
    shared fits of ``cfg.alpha_fit``), and keeps its label colours where the clusters
    overlap. ``last`` (the stage's last refresh, which also restarts) smooths the labels
    (``cfg.smooth``: 0.5-1.3 s for 2,048 leaves on 2 cores, too slow for a live refresh).
    """
    messages: list[str] = []
    res = int(round(leaf_sums.shape[1] ** 0.5))
    reliable, _ = reliability(tree, leaf_sums, cfg)
    cut = cut_nodes(tree, reliable)
    n_cut = len(cut)
    span = tree.leaf_hi[cut] - tree.leaf_lo[cut]
    cut_sums = range_sums(leaf_sums, tree.leaf_lo[cut], tree.leaf_hi[cut])
    # Quick fits only where they can hold: the reliable nodes (others keep ok = False and
    # take the percentile diffuse level).
    rel0 = np.flatnonzero(reliable[cut])
    nf = {"alpha": np.zeros(n_cut, np.float32), "rho_s": np.zeros(n_cut, np.float32),
          "diffuse": np.zeros(n_cut, np.float32), "ok": np.zeros(n_cut, bool)}
    if len(rel0):
        part = node_fits(cut_sums[rel0], fit_cfg, None if restart else _previous_fits(tree, prev, cut[rel0]))
        for key in nf:
            nf[key][rel0] = part[key]
    cut_fit = np.full((n_cut, 3), np.nan, np.float32)
    ok0 = nf["ok"].astype(bool)
    cut_fit[ok0] = np.stack([nf["alpha"], nf["rho_s"], nf["diffuse"]], 1)[ok0]
    diffuse = node_diffuse(cut_sums, nf, cfg, fit_cfg)
    x, wx = spec_buffers(cut_sums, diffuse, cfg, fit_cfg)
    rel = reliable[cut] & (nf["ok"].astype(bool) if cfg.features == "fit" else True)
    n_rel = int(rel.sum())
    k = min(int(k_wanted), n_rel, kmeans.KMAX)
    if n_rel == 0:
        worst = cut[np.argmax(tree.leaf_hi[cut] - tree.leaf_lo[cut])]
        messages.append("no region has enough IR samples for clustering yet: keep scanning, "
                        f"e.g. the region {_where(tree, np.array([worst]))}")
        k = 1
    elif k < k_wanted and n_rel < k_wanted:
        messages.append(f"only {n_rel} region(s) have reliable IR samples: using {k} cluster(s) "
                        f"instead of {k_wanted}; scan more to support more")

    if cfg.features == "fit":
        feat = np.stack([np.log(np.maximum(nf["alpha"], 1e-3)),
                         cfg.rho_weight * np.log(np.maximum(nf["rho_s"], 1e-9))], 1).astype(np.float32)
        fw = np.ones_like(feat)
    else:
        feat, fw = x, wx
    cap = _pad(n_cut)
    fp, fwp, validp = _padded(feat, cap), _padded(fw, cap), _padded(rel, cap)
    lab = np.zeros(n_cut, np.int64)
    c = np.zeros((1, feat.shape[1]), np.float32)
    m = np.zeros_like(c)
    if n_rel > 0:
        if prev is not None and prev.k == k and prev.centres.shape[1] == feat.shape[1] and not restart:
            lab_r, c, m, _ = kmeans.kmeans_from(jnp.asarray(fp), jnp.asarray(fwp), jnp.asarray(validp),
                                                jnp.asarray(prev.centres), jnp.asarray(prev.centre_mask))
        else:
            lab_r, c, m = kmeans.kmeans(jnp.asarray(fp), jnp.asarray(fwp), jnp.asarray(validp),
                                        jax.random.PRNGKey(cfg.seed), k=k, restarts=cfg.restarts, iters=cfg.iters)
        c, m = np.asarray(c), np.asarray(m)
        lab[rel] = np.asarray(lab_r)[:n_cut][rel]
        if cfg.features == "fit":
            # Reliable nodes far from their centre straddle materials: keep them out of the pool.
            off = np.sqrt(((feat - c[lab]) ** 2).sum(1))
            typical = rel & (off <= cfg.pool_tol)
        # Unreliable nodes: L2 between their diffuse-free HBSAB and each centre's, the
        # centre's HBSAB being its Ward lobe when the features are fits.
        cb, cm = (entry_lobes(c[:, 0], c[:, 1] / cfg.rho_weight, res, fit_cfg.subsamples),
                  np.ones((k, res * res), np.float32)) \
            if cfg.features == "fit" else (c, m)
        lab_u, dist = kmeans.assign(jnp.asarray(_padded(x, cap)), jnp.asarray(_padded(wx, cap)),
                                    jnp.asarray(cb), jnp.asarray(cm))
        lab_u, dist = np.asarray(lab_u)[:n_cut], np.asarray(dist)[:n_cut]
        lab[~rel] = lab_u[~rel]

    leaf_label = np.repeat(lab, span).astype(np.int32)
    leaf_known = np.repeat(rel, span)
    if n_rel > 0:
        # Leaves of unreliable nodes that share no entry with any centre (or all of them,
        # with unreliable="nearest" or "profile") take the label of the nearest known leaf.
        lost = np.repeat(~rel & ((dist >= 1e29) | (cfg.unreliable != "buffer")), span)
        if cfg.unreliable == "profile" and lost.any():
            units = split_units(tree, cut[~rel], cfg.unit_points)
            lo, hi = tree.leaf_lo[units], tree.leaf_hi[units]
            ulab, uconf = profile_labels(range_sums(leaf_sums, lo, hi), np.exp(c[:, 0]), fit_cfg, cfg.w_entry,
                                         cfg.profile_max_deg)
            for a, b, j in zip(lo[uconf >= cfg.confident_chi], hi[uconf >= cfg.confident_chi],
                               ulab[uconf >= cfg.confident_chi]):
                leaf_label[a:b], leaf_known[a:b], lost[a:b] = j, True, False
        if lost.any():
            lc = tree.centre[tree.node_of_leaf]
            src = np.flatnonzero(leaf_known)
            dst = np.flatnonzero(lost)
            kn = min(cfg.vote, len(src))
            near, dist2 = nearest(lc[dst], lc[src], kn)
            votes = np.zeros((len(dst), k))
            np.add.at(votes, (np.repeat(np.arange(len(dst)), kn), leaf_label[src[near]].ravel()),
                      1.0 / (np.sqrt(dist2).ravel() + 1e-4))
            leaf_label[dst] = votes.argmax(1)
    leaf_diffuse = np.repeat(diffuse, span).astype(np.float32) if cfg.pool_diffuse else None
    if prev is not None and n_rel > 0:
        perm = _match(prev.leaf_label, leaf_label, k, np.diff(tree.leaf_start).astype(np.float64))
        inv = np.argsort(perm)
        leaf_label = perm[leaf_label].astype(np.int32)
        c, m = c[inv], m[inv]
    if cfg.pool == "reliable" and n_rel > 0:
        leaf_pool = np.repeat(typical if cfg.features == "fit" else rel, span)
    else:
        leaf_pool = np.ones(len(leaf_label), bool)
    leaf_pool = leaf_pool.astype(np.float32)
    weights = pool_weights(np.eye(k, dtype=np.float32)[leaf_label], leaf_pool)
    # Pool the cut nodes' sums rather than the leaves' when every node's leaves share one
    # weight (the usual case: the same sums, without another pass over all leaf buffers).
    node_w = weights[tree.leaf_lo[cut]]
    # A live refresh whose clusters match the last one's refits them from its fits.
    start = None
    if prev is not None and not restart and prev.k == k and n_rel > 0 and prev.ok.all():
        start = np.stack([prev.alpha, prev.rho_s, prev.diffuse], 1)
    if np.array_equal(np.repeat(node_w, span, 0), weights):
        r = fit_clusters(cut_sums, node_w, fit_cfg, diffuse if cfg.pool_diffuse else None, start)
    else:
        r = fit_clusters(leaf_sums, weights, fit_cfg, leaf_diffuse, start)
    ok, at_cap = cluster_ok(r)
    ok, at_cap = ok & (n_rel > 0), at_cap & (n_rel > 0)
    alpha, alpha_sigma = r["alpha"].astype(np.float32), r["alpha_sigma"].astype(np.float32)
    if cfg.alpha_fit == "shared" and restart:
        alpha, alpha_sigma = shared_alphas(alpha, alpha_sigma, ok,
                                           lambda j: cut_sums[np.flatnonzero(node_w[:, j] > 0)],
                                           cfg.shared_min_alpha, fit_cfg)
    if last and cfg.smooth > 0 and n_rel > 0 and k > 1:
        leaf_label = smooth_labels(tree, leaf_sums, leaf_label, leaf_pool, alpha, ok, cfg, fit_cfg)
    cut_label = leaf_label[tree.leaf_lo[cut]]
    for j in np.flatnonzero(at_cap):
        nodes = cut[cut_label == j]
        where = f"the region {_where(tree, nodes)}" if len(nodes) else "it"
        messages.append(f"cluster {j}: the highlight's peak is not resolved (the fit's lobe rests on its cap); "
                        f"alpha {float(alpha[j]):.3g} is read from its flanks and may read high: scan {where} "
                        "facing the sensor")
    for j in np.flatnonzero(~ok):
        nodes = cut[cut_label == j]
        if len(nodes) and n_rel > 0:
            messages.append(f"cluster {j}: too few IR samples to fit alpha ({int(r['n_samples'][j])} entries); "
                            f"scan the region {_where(tree, nodes)} from more directions")
    return Clusters(labels=leaf_label[tree.leaf_of_point], leaf_label=leaf_label, k=k,
                    alpha=alpha, alpha_sigma=alpha_sigma,
                    rms=r["rms"].astype(np.float32), rho_s=r["rho_s"].astype(np.float32),
                    diffuse=r["diffuse"].astype(np.float32), n_samples=r["n_samples"].astype(np.int64),
                    ok=ok, centres=c, centre_mask=m, cut=cut.astype(np.int32), cut_reliable=rel,
                    leaf_diffuse=leaf_diffuse, leaf_pool=leaf_pool, cut_fit=cut_fit, messages=messages)
