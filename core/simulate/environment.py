"""Procedural HDR environment maps in the board frame, and lookups into them.

Maps are equirectangular (H, 2H, 3) float32 radiance, the recording format's convention:
columns run from azimuth -pi (left) to +pi (right), azimuth from +x toward +y, top row +z.
Written here rather than taken from ``core/sphere_map`` so a convention slip cannot
hide in both the simulator and the solver (a test checks they agree).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

ENVIRONMENTS = ("office", "outdoor-sky", "uniform")


def pixel_directions(height: int, width: int) -> np.ndarray:
    """Unit directions of the pixel centres, (H, W, 3)."""
    az = -np.pi + (np.arange(width) + 0.5) * (2.0 * np.pi / width)
    pol = (np.arange(height) + 0.5) * (np.pi / height)
    s = np.sin(pol)[:, None]
    return np.stack([s * np.cos(az)[None, :], s * np.sin(az)[None, :],
                     np.repeat(np.cos(pol)[:, None], width, 1)], -1)


def pixel_solid_angles(height: int, width: int) -> np.ndarray:
    """Exact solid angle of each pixel, (H, W); sums to 4 pi."""
    edges = np.cos(np.arange(height + 1) * (np.pi / height))
    return np.repeat(((edges[:-1] - edges[1:]) * (2.0 * np.pi / width))[:, None], width, 1)


def direction_to_pixel(d: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions (..., 3) -> continuous (row, col), pixel centres at integer + 0.5."""
    az = np.arctan2(d[..., 1], d[..., 0])
    r = np.sqrt(np.einsum("...k,...k->...", d, d))
    pol = np.arccos(np.clip(d[..., 2] / np.maximum(r, 1e-12), -1.0, 1.0))
    return pol * (height / np.pi), (az + np.pi) * (width / (2.0 * np.pi))


def lookup(image: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear radiance along directions d (..., 3) from an (H, W, C) map -> (..., C).

    Wraps in azimuth, clamps at the poles.
    """
    H, W, C = image.shape
    row, col = direction_to_pixel(d, H, W)
    r = np.clip(row - 0.5, 0.0, H - 1.0)
    c = col - 0.5
    r0 = np.minimum(r.astype(np.int64), H - 2) if H > 1 else np.zeros(r.shape, np.int64)
    c0 = np.floor(c).astype(np.int64)
    fr, fc = (r - r0)[..., None], (c - c0)[..., None]
    c0 %= W
    c1 = (c0 + 1) % W
    r1 = np.minimum(r0 + 1, H - 1)
    flat = image.reshape(-1, C)
    top = flat[r0 * W + c0] * (1 - fc) + flat[r0 * W + c1] * fc
    bot = flat[r1 * W + c0] * (1 - fc) + flat[r1 * W + c1] * fc
    return top * (1 - fr) + bot * fr


def downsample(image: np.ndarray) -> np.ndarray:
    """Halve an equirectangular map, averaging 2x2 blocks by solid angle (H, W even)."""
    H, W, C = image.shape
    w = pixel_solid_angles(H, W)[..., None]
    num = (image * w).reshape(H // 2, 2, W // 2, 2, C).sum((1, 3))
    den = w.reshape(H // 2, 2, W // 2, 2, 1).sum((1, 3))
    return (num / den).astype(image.dtype)


def _box_exit(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Where rays from o (3,) inside the box [lo, hi] leave it: (points (N,3), axis (N,), side (N,))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(d > 0, (hi - o) / d, np.inf)
        t_lo = np.where(d < 0, (lo - o) / d, np.inf)
    t_axis = np.minimum(t_hi, t_lo)
    axis = np.argmin(t_axis, -1)
    t = np.take_along_axis(t_axis, axis[:, None], 1)[:, 0]
    side = np.take_along_axis(d, axis[:, None], 1)[:, 0] > 0
    return o + t[:, None] * d, axis, side


def office(height: int = 256) -> np.ndarray:
    """A small office (paper §7): four ceiling area lights, coloured walls, a window, a
    desk under the board. (H, 2H, 3) radiance; the board sits on the desk."""
    ss = 2  # supersampling so light edges are area-averaged, not aliased
    d = pixel_directions(height * ss, 2 * height * ss).reshape(-1, 3)
    eye = np.array([0.0, 0.0, 0.05])
    lo, hi = np.array([-2.2, -1.9, -0.8]), np.array([2.6, 2.1, 1.8])
    p, axis, side = _box_exit(eye, d, lo, hi)
    L = np.zeros((d.shape[0], 3))
    height_frac = ((p[:, 2] - lo[2]) / (hi[2] - lo[2]))[:, None]
    walls = {(0, True): (0.50, 0.44, 0.30), (0, False): (0.24, 0.29, 0.40),
             (1, True): (0.30, 0.40, 0.30), (1, False): (0.45, 0.45, 0.45)}
    for (ax, sd), colour in walls.items():
        m = (axis == ax) & (side == sd)
        L[m] = np.asarray(colour) * (0.55 + 0.45 * height_frac[m])
    floor = (axis == 2) & ~side
    L[floor] = (0.09, 0.08, 0.07)
    ceil = (axis == 2) & side
    L[ceil] = (0.38, 0.38, 0.36)
    for cx in (-0.9, 0.9):
        for cy in (-0.7, 0.9):
            lit = ceil & (np.abs(p[:, 0] - cx) < 0.3) & (np.abs(p[:, 1] - cy) < 0.6)
            L[lit] = np.array([1.0, 0.96, 0.88]) * 14.0
    window = (axis == 1) & side & (np.abs(p[:, 0] - 0.4) < 0.8) & (p[:, 2] > 0.1) & (p[:, 2] < 1.3)
    L[window] = (1.6, 2.0, 2.6)
    door = (axis == 1) & ~side & (np.abs(p[:, 0] + 1.2) < 0.45) & (p[:, 2] < 1.3)
    L[door] = (0.22, 0.13, 0.07)
    # the desk: everything below the board's horizon within its edges
    down = d[:, 2] < 0
    with np.errstate(divide="ignore"):
        t_desk = np.where(down, -eye[2] / d[:, 2], np.inf)
    q = eye + t_desk[:, None] * d
    desk = down & (np.abs(q[:, 0]) < 0.7) & (np.abs(q[:, 1]) < 0.5)
    L[desk] = (0.07, 0.05, 0.035)
    img = L.reshape(height * ss, 2 * height * ss, 3).astype(np.float32)
    return downsample(img)


def outdoor_sky(height: int = 256) -> np.ndarray:
    """A clear sky with a (widened) sun and a brown ground, (H, 2H, 3) radiance."""
    ss = 2
    d = pixel_directions(height * ss, 2 * height * ss)
    z = d[..., 2:3]
    zenith, horizon = np.array([0.30, 0.45, 0.85]), np.array([0.85, 0.90, 0.95])
    up = np.clip(z, 0, 1) ** 0.5
    sky = (horizon * (1 - up) + zenith * up) * 1.3
    ground = np.array([0.16, 0.12, 0.08]) * (0.8 + 0.2 * np.cos(7 * np.arctan2(d[..., 1:2], d[..., 0:1])))
    L = np.where(z >= 0, sky, ground)
    az, el = np.radians(40.0), np.radians(35.0)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    in_sun = (d @ sun) > np.cos(np.radians(2.5))
    L = np.where(in_sun[..., None], np.array([1.0, 0.95, 0.85]) * 150.0, L)
    return downsample(L.astype(np.float32))


def uniform(height: int = 64, radiance=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Constant radiance everywhere (a known answer: D(n) = L for every n)."""
    return np.broadcast_to(np.asarray(radiance, np.float32), (height, 2 * height, 3)).copy()


@lru_cache(maxsize=4)
def make(name: str) -> np.ndarray:
    """The named environment map, (H, 2H, 3) float32, read-only (cached: maps are
    deterministic and a second of work each)."""
    builders = {"office": office, "outdoor-sky": outdoor_sky, "uniform": uniform}
    if name not in builders:
        raise ValueError(f"environment {name!r} is unknown; choose one of {ENVIRONMENTS}")
    img = builders[name]()
    img.flags.writeable = False
    return img
