"""Procedural test environments over the two-square sphere map, for tests and benchmarks.

``office``: the paper's setting in miniature: a dim room (warm floor, grey walls, a
brighter ceiling) lit by four rectangular ceiling panels and a window; ``sky``: a smooth
gradient with a small sun. Radiance is linear RGB; both are (2, R, R, 3) float32.
"""
from __future__ import annotations

import numpy as np

from .sphere_lookup import texel_directions


def _room(d: np.ndarray) -> np.ndarray:
    z = d[..., 2:3]
    floor = np.array([0.25, 0.18, 0.12])
    wall = np.array([0.35, 0.35, 0.38])
    ceiling = np.array([0.6, 0.6, 0.6])
    t = np.clip(z, -1, 1)
    return np.where(t < 0, floor + (wall - floor) * (1 + t), wall + (ceiling - wall) * t)


def _panel(d: np.ndarray, centre: np.ndarray, half_u: float, half_v: float, rgb) -> np.ndarray:
    """A rectangle on the plane z = centre_z, seen from the origin, as radiance (..., 3)."""
    up = d[..., 2] > 1e-3
    s = np.where(up, centre[2] / np.where(up, d[..., 2], 1.0), 0.0)
    x, y = d[..., 0] * s, d[..., 1] * s
    inside = up & (np.abs(x - centre[0]) <= half_u) & (np.abs(y - centre[1]) <= half_v)
    return inside[..., None] * np.asarray(rgb, np.float64)


def office(res: int = 128) -> np.ndarray:
    d = texel_directions(res).astype(np.float64)
    L = _room(d)
    for cx, cy in ((0.6, 0.6), (-0.6, 0.6), (-0.6, -0.6), (0.6, -0.6)):
        L = L + _panel(d, np.array([cx, cy, 1.2]), 0.25, 0.12, (18.0, 17.0, 15.0))
    # A window on the +x wall: a bright patch around azimuth 0, elevation 10-40 degrees.
    el = np.arcsin(np.clip(d[..., 2], -1, 1))
    az = np.arctan2(d[..., 1], d[..., 0])
    win = (np.abs(az) < 0.35) & (el > 0.17) & (el < 0.7)
    L = L + win[..., None] * np.array([2.0, 2.4, 3.0])
    return L.astype(np.float32)


def sky(res: int = 128) -> np.ndarray:
    d = texel_directions(res).astype(np.float64)
    z = d[..., 2:3]
    L = np.where(z > 0, np.array([0.4, 0.6, 1.0]) * (1.2 - 0.7 * z), np.array([0.2, 0.17, 0.12]))
    sun = np.array([0.5, 0.3, 0.81])
    sun /= np.linalg.norm(sun)
    L = L + ((d @ sun) > np.cos(0.05))[..., None] * np.array([200.0, 190.0, 170.0])
    return L.astype(np.float32)
