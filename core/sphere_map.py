"""Square parameterisations of the hemisphere and sphere, and the equirectangular map.

The paper stores HBSABs and the environment over squares "according to [PH03]": an
octahedron unfolded onto a square. Here the upper hemisphere (z >= 0) maps onto one
square; the full sphere is two squares (face 0: z >= 0, face 1: z < 0), the paper's
2 x 128^2 environment. uv are in [0, 1]^2 with texel (row, col) = (v * res, u * res).

The equirectangular convention is the recording format's: columns run from azimuth
-pi (left edge) to +pi (right edge), azimuth measured from +x toward +y; the top row
is +z.
"""
from __future__ import annotations

import numpy as np


def hemi_to_square(d: np.ndarray) -> np.ndarray:
    """Directions (..., 3) with z >= 0 (|z| is used) -> uv (..., 2) in [0, 1]^2."""
    d = np.asarray(d, np.float64)
    l1 = np.abs(d).sum(-1, keepdims=True)
    p = d / np.where(l1 > 0, l1, 1.0)
    s = p[..., 0] + p[..., 1]
    t = p[..., 0] - p[..., 1]
    return np.stack([(s + 1.0) * 0.5, (t + 1.0) * 0.5], -1)


def square_to_hemi(uv: np.ndarray) -> np.ndarray:
    """uv (..., 2) in [0, 1]^2 -> unit directions (..., 3) with z >= 0."""
    uv = np.asarray(uv, np.float64)
    s = uv[..., 0] * 2.0 - 1.0
    t = uv[..., 1] * 2.0 - 1.0
    px = (s + t) * 0.5
    py = (s - t) * 0.5
    pz = 1.0 - np.abs(px) - np.abs(py)
    p = np.stack([px, py, pz], -1)
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


def sphere_to_squares(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directions (..., 3) -> (face (...,) int, uv (..., 2)); face 1 holds z < 0."""
    d = np.asarray(d, np.float64)
    face = (d[..., 2] < 0).astype(np.int64)
    return face, hemi_to_square(d)


def squares_to_sphere(face: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`sphere_to_squares`: unit directions (..., 3)."""
    d = square_to_hemi(uv)
    return d * np.where(np.asarray(face)[..., None] == 1, [1.0, 1.0, -1.0], 1.0)


def texel_index(uv: np.ndarray, res: int) -> np.ndarray:
    """uv (..., 2) -> flat texel index (...,) in [0, res*res), row-major (v, u)."""
    ij = np.clip((np.asarray(uv) * res).astype(np.int64), 0, res - 1)
    return ij[..., 1] * res + ij[..., 0]


def texel_uv(res: int) -> np.ndarray:
    """Texel centres, (res, res, 2) uv; [row, col] = (v, u)."""
    c = (np.arange(res) + 0.5) / res
    u, v = np.meshgrid(c, c)
    return np.stack([u, v], -1)


def hemi_texel_directions(res: int) -> np.ndarray:
    """Unit directions of the hemisphere square's texel centres, (res, res, 3)."""
    return square_to_hemi(texel_uv(res))


def hemi_texel_solid_angles(res: int, supersample: int = 4) -> np.ndarray:
    """Solid angle of each texel of the hemisphere square, (res, res); sums to 2*pi.

    Integrated with ``supersample``^2 midpoint samples per texel of the exact Jacobian
    |p . (dp/du x dp/dv)| / |p|^3 of the unnormalised octahedral point p(u, v).
    """
    n = res * supersample
    c = (np.arange(n) + 0.5) / n
    u, v = np.meshgrid(c, c)
    s, t = u * 2.0 - 1.0, v * 2.0 - 1.0
    px, py = (s + t) * 0.5, (s - t) * 0.5
    pz = 1.0 - np.abs(px) - np.abs(py)
    sx, sy = np.sign(px), np.sign(py)
    # dp/ds and dp/dt; ds = 2 du and dt = 2 dv give the factor 4.
    dps = np.stack([np.full_like(px, 0.5), np.full_like(px, 0.5), -(sx + sy) * 0.5], -1)
    dpt = np.stack([np.full_like(px, 0.5), np.full_like(px, -0.5), -(sx - sy) * 0.5], -1)
    p = np.stack([px, py, pz], -1)
    jac = np.abs((p * np.cross(dps, dpt)).sum(-1)) / np.linalg.norm(p, axis=-1) ** 3 * 4.0
    dw = jac / (n * n)
    return dw.reshape(res, supersample, res, supersample).sum((1, 3))


def equirect_directions(height: int, width: int) -> np.ndarray:
    """Unit directions of equirectangular pixel centres, (H, W, 3)."""
    az = -np.pi + (np.arange(width) + 0.5) / width * 2.0 * np.pi
    el = np.pi / 2 - (np.arange(height) + 0.5) / height * np.pi
    az, el = np.meshgrid(az, el)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


def equirect_solid_angles(height: int, width: int) -> np.ndarray:
    """Solid angle of each equirectangular pixel, (H, W); sums to 4*pi."""
    el0 = np.pi / 2 - np.arange(height) / height * np.pi
    el1 = np.pi / 2 - (np.arange(height) + 1) / height * np.pi
    band = (np.sin(el0) - np.sin(el1)) * (2.0 * np.pi / width)
    return np.repeat(band[:, None], width, axis=1)


def directions_to_equirect_pixel(d: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions (..., 3) -> continuous (row, col) pixel coordinates (centre of pixel 0 at 0.5)."""
    d = np.asarray(d, np.float64)
    az = np.arctan2(d[..., 1], d[..., 0])
    el = np.arcsin(np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), -1.0, 1.0))
    col = (az + np.pi) / (2.0 * np.pi) * width
    row = (np.pi / 2 - el) / np.pi * height
    return row, col


def squares_to_equirect(squares: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resample a (2, R, R, C) two-square map onto an (H, W, C) equirectangular map (nearest texel)."""
    res = squares.shape[1]
    face, uv = sphere_to_squares(equirect_directions(height, width))
    idx = texel_index(uv, res)
    flat = squares.reshape(2, res * res, -1)
    return flat[face, idx].reshape(height, width, -1)


def equirect_to_squares(equi: np.ndarray, res: int, supersample: int = 4) -> np.ndarray:
    """Resample an (H, W, C) equirectangular map onto (2, res, res, C) squares.

    Each texel averages ``supersample``^2 bilinear look-ups, so radiance is preserved in
    the mean.
    """
    import cv2

    h, w = equi.shape[:2]
    n = res * supersample
    out = []
    for f in (0, 1):
        d = squares_to_sphere(np.full((n, n), f), texel_uv(n))
        row, col = directions_to_equirect_pixel(d, h, w)
        # Wrap in azimuth by padding one column on each side.
        pad = np.concatenate([equi[:, -1:], equi, equi[:, :1]], 1).astype(np.float32)
        m = cv2.remap(pad, (col + 0.5).astype(np.float32), (row - 0.5).astype(np.float32),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        m = m.reshape(n, n, -1)
        out.append(m.reshape(res, supersample, res, supersample, -1).mean((1, 3)))
    return np.stack(out).astype(np.float32)
