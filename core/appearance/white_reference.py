"""The marker white reference of one RGB frame (paper §4.2), until core.lighting.white_calib lands.

The four white circles' centres are projected into the image; the unsaturated pixels
within half a projected radius of each centre are averaged into one reference white
(3,), by which the whole frame is divided.
"""
from __future__ import annotations

import numpy as np

SATURATED = 250 / 255


def white_reference(rgb8: np.ndarray, lut: np.ndarray, T_board_cam: np.ndarray, K: np.ndarray,
                    markers: dict) -> np.ndarray | None:
    """rgb8 (H, W, 3) uint8 codes, lut (256,) their linear values in [0, 1] -> reference
    white (3,) linear, or None when no circle is seen."""
    h, w = rgb8.shape[:2]
    c = np.asarray(markers["centers_m"], np.float64)
    P = np.concatenate([c, np.zeros((len(c), 1))], 1)
    T = np.asarray(T_board_cam, np.float64)
    pc = (P - T[:3, 3]) @ T[:3, :3]
    samples = []
    for p in pc:
        if p[2] <= 0.05:
            continue
        u = K[0, 0] * p[0] / p[2] + K[0, 2]
        v = K[1, 1] * p[1] / p[2] + K[1, 2]
        r = 0.5 * K[0, 0] * float(markers["radius_m"]) / p[2]
        if not (r <= u < w - r and r <= v < h - r) or r < 1.0:
            continue
        i0, i1, j0, j1 = int(v - r), int(v + r) + 1, int(u - r), int(u + r) + 1
        patch = lut[rgb8[i0:i1, j0:j1]]
        yy, xx = np.mgrid[i0:i1, j0:j1]
        disk = (yy - v) ** 2 + (xx - u) ** 2 <= r * r
        ok = disk & (patch.max(-1) < SATURATED)
        samples.append(patch[ok])
    if not samples or sum(len(s) for s in samples) == 0:
        return None
    ref = np.concatenate(samples).mean(0)
    return ref if np.all(ref > 1e-4) else None
