"""Look-ups on the octahedral hemisphere square and the two-square sphere map, in jax.

The convention is :mod:`..sphere_map`'s (uv in [0, 1]^2, texel [row, col] = (v, u),
face 1 holds z < 0); these are traceable twins of its numpy functions for use inside
jitted per-frame kernels, checked against them in tests/test_shading_lookup.py.

Tables hold a value per texel centre; bilinear reads use a copy padded with one texel
taken from the other face (:func:`pad_squares`), so they are continuous over the equator.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..sphere_map import squares_to_sphere, texel_uv


def hemi_uv(d: jnp.ndarray) -> jnp.ndarray:
    """Directions (..., 3) (|z| used) -> uv (..., 2) in [0, 1]^2."""
    l1 = jnp.abs(d).sum(-1, keepdims=True)
    p = d / jnp.where(l1 > 0, l1, 1.0)
    return jnp.stack([(p[..., 0] + p[..., 1] + 1.0) * 0.5, (p[..., 0] - p[..., 1] + 1.0) * 0.5], -1)


def texel_of(uv: jnp.ndarray, res: int) -> jnp.ndarray:
    """uv (..., 2) -> flat texel index (...,) int32, row-major (v, u)."""
    ij = jnp.clip(jnp.floor(uv * res).astype(jnp.int32), 0, res - 1)
    return ij[..., 1] * res + ij[..., 0]


def sphere_texel_of(d: jnp.ndarray, res: int) -> jnp.ndarray:
    """Directions (..., 3) -> flat index (...,) into a (2 * res * res) two-square texel grid."""
    return jnp.where(d[..., 2] < 0, res * res, 0) + texel_of(hemi_uv(d), res)


def pad_squares(grid: np.ndarray) -> np.ndarray:
    """A two-square texel grid (2, R, R, C) -> (2, R+2, R+2, C) with a one-texel border.

    Across a square's edge (the equator) lies the other face at the same uv, so the
    border copies the other face's edge texels; bilinear reads then need no seam cases.
    """
    g = np.asarray(grid)
    p = np.pad(g, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    o = g[::-1]
    p[:, 0, 1:-1], p[:, -1, 1:-1] = o[:, 0], o[:, -1]
    p[:, 1:-1, 0], p[:, 1:-1, -1] = o[:, :, 0], o[:, :, -1]
    return p


def sphere_bilinear(padded: jnp.ndarray, d: jnp.ndarray) -> jnp.ndarray:
    """Bilinear read of a padded two-square grid (2, R+2, R+2, C) at directions (M, 3) -> (M, C)."""
    return bilinear_flat(padded.reshape(-1, padded.shape[-1]), padded.shape[1] - 2, 0, d)


def bilinear_flat(flat: jnp.ndarray, res, offset, d: jnp.ndarray) -> jnp.ndarray:
    """Bilinear read of padded grids stored flat, (P, C), at directions d (..., 3) -> (..., C).

    res, offset: the grid's resolution R and its first row in ``flat`` (ints, or int
    arrays broadcasting with d[..., 0] to read a different grid per direction, as a
    mip pyramid stored end to end does).
    """
    return bilinear_flat_uv(flat, res, offset, hemi_uv(d), d[..., 2] < 0)


def bilinear_flat_uv(flat: jnp.ndarray, res, offset, uv: jnp.ndarray, lower: jnp.ndarray) -> jnp.ndarray:
    """:func:`bilinear_flat` at given square coordinates uv (..., 2) on face 1 where
    ``lower`` (...) else face 0: several levels read at one direction share its uv."""
    res = jnp.asarray(res)
    w = res + 2
    # Padded coordinates: texel centre i sits at i + 1.
    x = uv * res[..., None] + 0.5
    i0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, res[..., None])
    f = jnp.clip(x - i0, 0.0, 1.0)
    base = offset + jnp.where(lower, w * w, 0) + i0[..., 1] * w + i0[..., 0]
    fu, fv = f[..., 0:1], f[..., 1:2]
    top = flat[base] * (1 - fu) + flat[base + 1] * fu
    bot = flat[base + w] * (1 - fu) + flat[base + w + 1] * fu
    return top * (1 - fv) + bot * fv


def texel_directions(res: int) -> np.ndarray:
    """Unit directions of two-square texel centres, (2, res, res, 3) float32."""
    uv = texel_uv(res)
    return np.stack([squares_to_sphere(np.full(uv.shape[:2], f), uv) for f in (0, 1)]).astype(np.float32)


def tangent_frames(n: jnp.ndarray) -> jnp.ndarray:
    """Orthonormal frames (..., 3, 3) whose columns are (t, b, n) for unit normals n (..., 3).

    Branch-free construction (Duff et al. 2017), continuous except across z = 0, which
    is harmless here: frames are only built for fixed discretised normals.
    """
    s = jnp.where(n[..., 2] >= 0, 1.0, -1.0)
    a = -1.0 / (s + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    t = jnp.stack([1.0 + s * n[..., 0] ** 2 * a, s * b, -s * n[..., 0]], -1)
    bb = jnp.stack([b, s + n[..., 1] ** 2 * a, -n[..., 1]], -1)
    return jnp.stack([t, bb, n], -1)
