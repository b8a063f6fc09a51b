"""Projective point-to-plane ICP (KinectFusion's tracker) as jitted jax kernels.

Each source pixel's 3-D point is moved by the current estimate, projected into the
target (the model ray-cast from the previous pose) and paired with the target point at
that pixel; the Gauss-Newton step minimises the Huber-weighted distances to the target
tangent planes. open3d's own point-to-plane kernel was tried first: in 0.20 its normal
maps are not unit length and its steps stall millimetres from the answer on a board
scene, so the tracker is written out here, where it can be tested.

Ray anchors tie the pose to points known in the target frame: the four board circles,
whose centres are seen as rays from the camera. Depth alone leaves a motion free on
a solid of revolution standing on a plane (the turn about its axis: a ball on the
board); each anchor adds the distance from its known point to its ray, Huber-weighted,
with a total weight that is a fixed share of the depth term's.

Shapes are static per pyramid level (anchors are padded to ``MAX_ANCHORS``), so each
level compiles once per scan.
"""
from __future__ import annotations

from functools import partial

import numpy as np

MAX_ANCHORS = 4


def vertex_map(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (H, W) metres -> camera points (H, W, 3) float32 (z = 0 where no reading)."""
    h, w = depth_m.shape
    u = (np.arange(w, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0])
    v = (np.arange(h, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1])
    d = np.asarray(depth_m, np.float32)
    return np.stack([d * u[None, :], d * v[:, None], d], -1)


def normal_map(vmap: np.ndarray, step: int = 2, max_tan: float = 5.0) -> np.ndarray:
    """Unit normals (H, W, 3) float32 from central differences ``step`` pixels wide, facing the camera.

    A ray-cast TSDF is rippled at the voxel scale; differences over 2 pixels each side
    keep the normals within about a degree on a plane (1-pixel differences or the
    TSDF's own gradient are several degrees off, enough to hold a sliding camera back).
    Pixels whose stencil meets a missing reading or a depth step steeper than ``max_tan``
    times the stencil's lateral extent (an occluding edge, not a surface) get 0.
    """
    V = np.asarray(vmap, np.float32)
    k = int(step)
    dx = np.zeros_like(V)
    dy = np.zeros_like(V)
    dx[:, k:-k] = V[:, 2 * k:] - V[:, :-2 * k]
    dy[k:-k] = V[2 * k:] - V[:-2 * k]
    n = np.cross(dx, dy)
    nn = np.linalg.norm(n, axis=-1)
    z = V[..., 2]
    ok = (z > 0) & (nn > 0)
    ok[:, k:-k] &= (z[:, 2 * k:] > 0) & (z[:, :-2 * k] > 0)
    ok[k:-k] &= (z[2 * k:] > 0) & (z[:-2 * k] > 0)
    ok[:, :k] = ok[:, -k:] = False
    ok[:k] = ok[-k:] = False
    ok &= (np.abs(dx[..., 2]) < max_tan * np.abs(dx[..., 0])) & (np.abs(dy[..., 2]) < max_tan * np.abs(dy[..., 1]))
    n = n / np.where(nn > 0, nn, 1)[..., None]
    n *= np.where((n * V).sum(-1) > 0, -1.0, 1.0)[..., None].astype(np.float32)
    return np.where(ok[..., None], n, 0).astype(np.float32)


def _so3_exp(w):
    import jax.numpy as jnp

    th2 = jnp.dot(w, w)
    th = jnp.sqrt(th2 + 1e-30)
    W = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], w.dtype)
    a = jnp.where(th2 > 1e-12, jnp.sin(th) / th, 1.0 - th2 / 6.0)
    b = jnp.where(th2 > 1e-12, (1.0 - jnp.cos(th)) / (th2 + 1e-30), 0.5 - th2 / 24.0)
    return jnp.eye(3, dtype=w.dtype) + a * W + b * (W @ W)


def _skew(v):
    """(A, 3) vectors -> (A, 3, 3) cross-product matrices [v]x."""
    import jax.numpy as jnp

    z = jnp.zeros_like(v[:, 0])
    return jnp.stack([jnp.stack([z, -v[:, 2], v[:, 1]], -1),
                      jnp.stack([v[:, 2], z, -v[:, 0]], -1),
                      jnp.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def anchor_terms(T, origin_src, dir_src, point_tgt):
    """Each known point's offset from its ray and its Jacobian.

    T (4, 4) maps source to target coordinates; origin_src, dir_src (unit), point_tgt:
    (A, 3). Returns r (A, 3), the part of (ray origin - point) across the ray, and
    J (A, 3, 6), its derivative for an increment (rotation vector w, translation v)
    applied on the left of T. With o the origin, e the direction (both moved by T) and
    q = o - point: r = q - e (q.e), so dr = dq - de (q.e) - e (dq.e + q.de), where
    dq = -[o]x w + v and de = -[e]x w.
    """
    import jax.numpy as jnp

    o = origin_src @ T[:3, :3].T + T[:3, 3]
    e = dir_src @ T[:3, :3].T
    q = o - point_tgt
    s = (q * e).sum(1)
    r = q - e * s[:, None]
    So, Se = _skew(o), _skew(e)
    eT_So = jnp.einsum("ak,akj->aj", e, So)
    qT_Se = jnp.einsum("ak,akj->aj", q, Se)
    J_w = -So + s[:, None, None] * Se + e[:, :, None] * (eT_So + qT_Se)[:, None, :]
    J_v = jnp.eye(3, dtype=T.dtype)[None] - e[:, :, None] * e[:, None, :]
    return r, jnp.concatenate([J_w, J_v], 2)


@partial(__import__("jax").jit, static_argnames=("n_iter",))
def _icp_level(src, tgt_v, tgt_n, K, T0, anchors, n_iter: int, outlier_m, huber_m):
    import jax
    import jax.numpy as jnp

    origin_src, dir_src, point_tgt, anchor_w, anchor_share, anchor_huber_m = anchors

    h, w = tgt_v.shape[:2]
    tv = tgt_v.reshape(-1, 3)
    tn = tgt_n.reshape(-1, 3)
    valid_src = src[:, 2] > 0

    def normal_eqs(T):
        P = src @ T[:3, :3].T + T[:3, 3]
        z = jnp.where(P[:, 2] > 1e-6, P[:, 2], 1.0)
        u = jnp.floor(K[0, 0] * P[:, 0] / z + K[0, 2] + 0.5).astype(jnp.int32)
        v = jnp.floor(K[1, 1] * P[:, 1] / z + K[1, 2] + 0.5).astype(jnp.int32)
        inside = valid_src & (P[:, 2] > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = jnp.where(inside, v * w + u, 0)
        q, n = tv[idx], tn[idx]
        ok = inside & (q[:, 2] > 0) & (jnp.abs(n).sum(1) > 0)
        r = ((P - q) * n).sum(1)
        ok &= jnp.sqrt(((P - q) ** 2).sum(1)) < outlier_m
        ar = jnp.abs(r)
        wt = jnp.where(ok, jnp.where(ar < huber_m, 1.0, huber_m / jnp.maximum(ar, 1e-12)), 0.0)
        J = jnp.concatenate([jnp.cross(P, n), n], 1)
        Jw = J * wt[:, None]
        A = Jw.T @ J
        b = Jw.T @ r
        # Anchors: a share of the depth term's weight, split evenly over those given.
        ra, Ja = anchor_terms(T, origin_src, dir_src, point_tgt)
        da = jnp.sqrt((ra * ra).sum(1))
        hub = jnp.where(da < anchor_huber_m, 1.0, anchor_huber_m / jnp.maximum(da, 1e-12))
        wa = anchor_w * hub * anchor_share * wt.sum() / jnp.maximum(anchor_w.sum(), 1.0)
        A = A + jnp.einsum("a,aki,akj->ij", wa, Ja, Ja)
        b = b + jnp.einsum("a,aki,ak->i", wa, Ja, ra)
        return A, b, ok.sum(), (wt * r * r).sum(), wt.sum()

    def step(_, T):
        A, b, *_ = normal_eqs(T)
        x = jnp.linalg.solve(A + 1e-9 * jnp.eye(6, dtype=A.dtype), -b)
        D = jnp.eye(4, dtype=T.dtype)
        D = D.at[:3, :3].set(_so3_exp(x[:3])).at[:3, 3].set(x[3:])
        return D @ T

    T = jax.lax.fori_loop(0, n_iter, step, T0)
    A, b, count, wsse, wsum = normal_eqs(T)
    anchor_m = jnp.sqrt((anchor_terms(T, origin_src, dir_src, point_tgt)[0] ** 2).sum(1))
    return T, A, count, wsse, wsum, anchor_m


def _padded_anchors(anchors, share: float, huber_m: float):
    """The anchors (origin_src, dir_src, point_tgt, each (A <= MAX_ANCHORS, 3)) as the
    fixed-shape tuple ``_icp_level`` takes; None gives all-zero weights."""
    import jax.numpy as jnp

    O, D, Y = (np.zeros((MAX_ANCHORS, 3), np.float32) for _ in range(3))
    D[:, 2] = 1.0
    w = np.zeros(MAX_ANCHORS, np.float32)
    if anchors is not None:
        k = len(anchors[0])
        if k > MAX_ANCHORS:
            raise ValueError(f"at most {MAX_ANCHORS} anchors, got {k}")
        O[:k], D[:k], Y[:k] = (np.asarray(a, np.float32) for a in anchors)
        w[:k] = 1.0
    return (jnp.asarray(O), jnp.asarray(D), jnp.asarray(Y), jnp.asarray(w),
            jnp.float32(share), jnp.float32(huber_m))


def icp_point_to_plane(src_depth: np.ndarray, tgt_depth: np.ndarray, K: np.ndarray,
                       T_init: np.ndarray, iterations: tuple[int, ...],
                       outlier_m: float = 0.04, huber_m: float = 0.01, weak_ratio: float = 2e-3,
                       anchors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                       anchor_share: float = 0.1, anchor_huber_m: float = 0.005) -> dict:
    """Align a depth frame to a predicted one, coarse to fine.

    src_depth, tgt_depth: (H, W) metres on the same grid with intrinsics K (3, 3).
    T_init: (4, 4) initial T_tgt_src. iterations: Gauss-Newton steps per level, finest
    first (a level of k is the image subsampled by 2^k).
    anchors: optional (origin_src, dir_src, point_tgt), each (A, 3): rays in source
    coordinates (unit directions) that must pass through points known in target
    coordinates; their summed weight is ``anchor_share`` of the depth term's.

    Returns {"T" (4, 4) T_tgt_src, "fitness" (paired / valid source pixels, finest level),
    "rmse_m", "weak_dims" (how many motions the scene hardly constrains: eigenvalues of the
    6x6 system, rotations scaled by the median depth, below ``weak_ratio`` of the largest;
    a bare plane has 3), "cond", "anchor_m" (A,) each anchor's final distance to its ray}.
    """
    import jax.numpy as jnp

    anc = _padded_anchors(anchors, anchor_share, anchor_huber_m)
    n_anchor = 0 if anchors is None else len(anchors[0])
    T = jnp.asarray(T_init, jnp.float32)
    out = None
    for lvl in reversed(range(len(iterations))):
        s = 2 ** lvl
        Kl = np.asarray(K, np.float64).copy()
        Kl[:2] /= s
        sd = np.ascontiguousarray(src_depth[::s, ::s])
        tvm = vertex_map(np.ascontiguousarray(tgt_depth[::s, ::s]), Kl)
        tn = normal_map(tvm)
        T, A, count, wsse, wsum, anchor_m = _icp_level(
            jnp.asarray(vertex_map(sd, Kl).reshape(-1, 3)), jnp.asarray(tvm), jnp.asarray(tn),
            jnp.asarray(Kl, jnp.float32), T, anc, int(iterations[lvl]), float(outlier_m), float(huber_m))
        if lvl == 0:
            n_valid = max(1, int((sd > 0).sum()))
            out = (A, int(count), float(wsse), float(wsum), n_valid)
    A, count, wsse, wsum, n_valid = out
    A = np.asarray(A, np.float64)
    anchor_m = np.asarray(anchor_m, np.float64)[:n_anchor]
    if not (np.isfinite(A).all() and np.isfinite(np.asarray(T)).all()) or count < 6:
        return {"T": np.eye(4), "fitness": 0.0, "rmse_m": np.inf, "weak_dims": 6, "cond": np.inf,
                "anchor_m": np.full(n_anchor, np.inf)}
    L = float(np.median(src_depth[src_depth > 0]))
    S = np.diag([1 / L] * 3 + [1.0] * 3)
    ev = np.linalg.eigvalsh(S @ A @ S)
    return {"T": np.asarray(T, np.float64), "fitness": count / n_valid,
            "rmse_m": float(np.sqrt(wsse / max(wsum, 1e-12))),
            "weak_dims": int((ev < weak_ratio * ev[-1]).sum()), "cond": float(ev[-1] / max(ev[0], 1e-30)),
            "anchor_m": anchor_m}
