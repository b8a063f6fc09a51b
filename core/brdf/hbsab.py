"""Half-angle BRDF Sample Accumulation Buffers (HBSAB, paper §5.1, eq. 3).

An HBSAB discretises the half vector h over the octahedral hemisphere square of
``core/sphere_map.py`` (res x res entries, flat index row * res + col). Each entry keeps
a running weighted average v with weight w (eq. 3). Eq. 3 is kept as sums, so that a
whole frame's samples land in one scatter-add and node buffers are plain sums of their
children's::

    W = sum w,  WV = sum w v,          v = WV / W

Three more running sums ride along, each an average with the same weights:

    WQ = sum w q,  q = cos(theta_h) / sqrt(cos(theta_i) cos(theta_o))

    the ratio of the true bistatic Ward lobe to the paper's wi = wo = h lobe, which the
    bistatic fit option uses (:mod:`.fit`);

    WU, WT = sum w (u, v)

    the centroid of the samples' half vectors in the square, so the fit sees where an
    entry's samples fell rather than the entry's centre;

    WS = sum w over saturated samples,  WSV = sum w v_clip over them

    which are kept out of the average (their true value is unknown) but counted, with
    the value their clipped reading gives, a lower bound of the true one: the unsaturated
    samples' average of an entry with clipped ones is biased low (its brightest samples
    are missing), so the fit reads such an entry as a censored sample (:mod:`.fit`).

A buffer is a float32 array (..., res * res, NCH). Samples whose wi or wo is grazing
(cos <= min_cos), whose value or directions are not finite, or that are padding, get
weight 0 and add nothing, so NaN and inf never enter a buffer.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

W, WV, WQ, WU, WT, WS, WSV = range(7)
NCH = 7


@dataclass(frozen=True)
class HbsabConfig:
    """res: entries per side of the square; min_cos: grazing threshold on cos(theta_i) and cos(theta_o)."""

    res: int = 32
    min_cos: float = 0.15

    def __post_init__(self):
        if not 4 <= int(self.res) <= 512:
            raise ValueError(f"HBSAB res={self.res}: must be between 4 and 512")
        if not 0.0 <= float(self.min_cos) < 1.0:
            raise ValueError(f"HBSAB min_cos={self.min_cos}: must be in [0, 1)")


def empty(n_buffers: int, res: int) -> np.ndarray:
    """Zeroed buffers (n_buffers, res * res, NCH) float32."""
    return np.zeros((int(n_buffers), int(res) * int(res), NCH), np.float32)


# ---------------------------------------------------------------- octahedral square (jax)

def hemi_to_square(d: jnp.ndarray) -> jnp.ndarray:
    """jax twin of ``sphere_map.hemi_to_square``: directions (..., 3) -> uv (..., 2)."""
    l1 = jnp.sum(jnp.abs(d), -1, keepdims=True)
    p = d / jnp.where(l1 > 0, l1, 1.0)
    return jnp.stack([(p[..., 0] + p[..., 1] + 1.0) * 0.5, (p[..., 0] - p[..., 1] + 1.0) * 0.5], -1)


def square_to_hemi(uv: jnp.ndarray) -> jnp.ndarray:
    """jax twin of ``sphere_map.square_to_hemi``: uv (..., 2) -> unit directions (..., 3)."""
    s = uv[..., 0] * 2.0 - 1.0
    t = uv[..., 1] * 2.0 - 1.0
    px, py = (s + t) * 0.5, (s - t) * 0.5
    p = jnp.stack([px, py, 1.0 - jnp.abs(px) - jnp.abs(py)], -1)
    return p / jnp.linalg.norm(p, axis=-1, keepdims=True)


def texel_of(uv: jnp.ndarray, res: int) -> jnp.ndarray:
    """uv (..., 2) -> flat entry index (...,) int32, as ``sphere_map.texel_index``."""
    ij = jnp.clip(jnp.floor(uv * res).astype(jnp.int32), 0, res - 1)
    return ij[..., 1] * res + ij[..., 0]


def entry_centres(res: int) -> np.ndarray:
    """uv of every entry centre, (res * res, 2) float32 in flat order."""
    c = (np.arange(res) + 0.5) / res
    u, v = np.meshgrid(c, c)
    return np.stack([u.ravel(), v.ravel()], -1).astype(np.float32)


def entry_subsamples(uv: jnp.ndarray, n: int, res: int) -> jnp.ndarray:
    """Directions (..., n * n, 3) on an n x n grid spanning one entry around each uv (..., 2):
    an entry's samples spread over it, so a model of its average value is the mean over them."""
    off = ((np.arange(n) + 0.5) / n - 0.5) / res
    grid = np.stack(np.meshgrid(off, off), -1).reshape(-1, 2).astype(np.float32)
    return square_to_hemi(jnp.clip(uv[..., None, :] + jnp.asarray(grid), 0.0, 1.0))


def local_frames(normals: np.ndarray) -> np.ndarray:
    """Right-handed orthonormal frames (N, 3, 3), rows (tangent, bitangent, normal).

    The tangent is a fixed function of the normal (the branchless construction of
    Duff et al. 2017), so neighbouring points agree and their buffers can be averaged.
    """
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], -1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], -1)
    return np.stack([t, bt, n], 1).astype(np.float32)


# ---------------------------------------------------------------- samples -> buffers

def sample_rows(wi: jnp.ndarray, wo: jnp.ndarray, value: jnp.ndarray, valid: jnp.ndarray,
                res: int, min_cos: float, saturated: jnp.ndarray | None = None
                ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Local-frame samples -> (entry (S,) int32, row (S, NCH) float32) to add into a buffer.

    wi, wo: (S, 3) unit directions in the point's local frame (normal = +z);
    value: (S,) the sample's reflectance value; valid: (S,) bool (False = padding);
    saturated: (S,) bool, samples whose sensor reading clipped (default none).
    """
    ci, co = wi[:, 2], wo[:, 2]
    geo = valid & (ci > min_cos) & (co > min_cos)
    geo &= jnp.all(jnp.isfinite(wi), -1) & jnp.all(jnp.isfinite(wo), -1)
    sat = geo & (saturated if saturated is not None else jnp.zeros_like(valid))
    ok = geo & ~sat & jnp.isfinite(value)
    h = wi + wo
    h = h / jnp.maximum(jnp.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    h = jnp.where((ok | sat)[:, None], h, jnp.array([0.0, 0.0, 1.0], h.dtype))
    uv = hemi_to_square(h)
    q = h[:, 2] / jnp.sqrt(jnp.maximum(ci * co, 1e-12))
    w = jnp.where(ok, co, 0.0)
    v = jnp.where(ok, value, 0.0)
    ws = jnp.where(sat & jnp.isfinite(value), co, 0.0)
    # value is masked too, not just weighted by ws = 0: inf * 0 would put a NaN in the buffer.
    row = jnp.stack([w, w * v, w * jnp.where(ok, q, 0.0), w * uv[:, 0], w * uv[:, 1],
                     ws, ws * jnp.where(ws > 0, value, 0.0)], -1)
    return texel_of(uv, res), row.astype(jnp.float32)


@partial(jax.jit, static_argnames=("res", "min_cos"), donate_argnums=(0,))
def update(sums: jnp.ndarray, buf: jnp.ndarray, wi: jnp.ndarray, wo: jnp.ndarray,
           value: jnp.ndarray, valid: jnp.ndarray, res: int, min_cos: float,
           saturated: jnp.ndarray | None = None) -> jnp.ndarray:
    """Add samples into buffers in one scatter-add (eq. 3 as running sums).

    sums: (B, res * res, NCH) float32, donated (updated in place);
    buf: (S,) int32 which buffer each sample goes to; the rest as :func:`sample_rows`.
    """
    entry, row = sample_rows(wi, wo, value, valid, res, min_cos, saturated)
    return sums.at[buf, entry].add(row, mode="drop")


# ---------------------------------------------------------------- reading buffers

def averages(sums: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """Running averages of buffers (..., E, NCH): ``w``, ``v``, ``q``, ``sat`` (the saturated
    share of the weight), ``w_all`` (the weight with the saturated samples), ``v_low`` (the
    average over all samples, the saturated ones at their clipped value: a lower bound of the
    entry's true average) (..., E), ``uv`` (..., E, 2).

    Entries with no weight read v = 0, q = 1 and uv = the entry centre.
    """
    e = sums.shape[-2]
    res = int(round(e ** 0.5))
    w = sums[..., W]
    has = w > 0
    inv = jnp.where(has, 1.0 / jnp.where(has, w, 1.0), 0.0)
    centre = jnp.asarray(entry_centres(res))
    uv = jnp.where(has[..., None], sums[..., WU:WT + 1] * inv[..., None], centre)
    ws = sums[..., WS]
    w_all = w + ws
    inv_all = 1.0 / jnp.maximum(w_all, 1e-30)
    return {"w": w, "v": sums[..., WV] * inv, "q": jnp.where(has, sums[..., WQ] * inv, 1.0), "uv": uv,
            "sat": ws * inv_all, "w_all": w_all, "v_low": (sums[..., WV] + sums[..., WSV]) * inv_all}


def closest_half_angle_deg(sums: np.ndarray, w_min: float) -> np.ndarray:
    """Per buffer (..., E, NCH): the smallest angle between the normal and an entry's centre
    among entries holding more than w_min weight (saturated samples included), in degrees
    (...,); 90 where no entry does. Below about 10 degrees a buffer has seen its highlight's
    core; far above it the samples hold the lobe's tail or nothing of it."""
    res = int(round(sums.shape[-2] ** 0.5))
    deg = np.degrees(np.arccos(np.clip(np.asarray(square_to_hemi(jnp.asarray(entry_centres(res))))[:, 2], -1, 1)))
    sums = np.asarray(sums)
    heavy = (sums[..., W] + sums[..., WS]) > w_min
    return np.where(heavy, deg.astype(np.float32), np.float32(90.0)).min(-1)

