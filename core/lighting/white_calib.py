"""RGB white calibration (§4.2).

The calibrated positions of the white circles are projected into each RGB frame; the
pixels they cover are averaged into a reference white, and the frame is divided by it
per channel. That removes colour shifts and exposure changes from frame to frame. A
frame where no circle is in view gets no reference and is reported.
"""
from __future__ import annotations

import numpy as np


def circle_samples(markers_meta: dict, shrink: float = 0.6, n_ring: int = 6) -> np.ndarray:
    """Points (4, S, 3) on each circle of the board (inner ``shrink`` of the radius, away
    from the black edge), in the board frame."""
    C = np.asarray(markers_meta["centers_m"], np.float64)
    r = float(markers_meta["radius_m"]) * shrink
    pts = [np.zeros(2)]
    for k in range(1, n_ring + 1):
        m = 6 * k
        a = np.arange(m) * 2 * np.pi / m
        pts.extend(np.stack([np.cos(a), np.sin(a)], 1) * r * k / n_ring)
    off = np.asarray(pts)
    xy = C[:, None, :] + off[None]
    return np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], -1)


SATURATED = 250 / 255   # a linear value at or above this is clipped, not a measurement


def reference_white(img: np.ndarray, T_board_rgb: np.ndarray, K_rgb: np.ndarray, markers_meta: dict,
                    min_samples: int = 20, lut: np.ndarray | None = None) -> tuple[np.ndarray | None, int]:
    """Mean colour of the circles in an RGB frame.

    img: (H, W, 3) linear float, or uint8 codes with ``lut`` (256,) their linear values in
    [0, 1] (only the sampled codes are converted, and clipped samples, SATURATED, are left
    out); T_board_rgb (4, 4); K_rgb (3, 3).
    Returns (white (3,) or None when no circle is in view, number of circles used).
    A circle counts when all of its samples land inside the image in front of the camera.
    """
    h, w = img.shape[:2]
    S = circle_samples(markers_meta)
    R, t = T_board_rgb[:3, :3], T_board_rgb[:3, 3]
    P = (S.reshape(-1, 3) - t) @ R
    z = P[:, 2]
    zs = np.where(z > 1e-6, z, 1.0)
    u = np.floor(K_rgb[0, 0] * P[:, 0] / zs + K_rgb[0, 2] + 0.5).astype(np.int64)
    v = np.floor(K_rgb[1, 1] * P[:, 1] / zs + K_rgb[1, 2] + 0.5).astype(np.int64)
    ok = ((z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)).reshape(S.shape[:2])
    # The board must face the camera (seen from above).
    if R[2, 2] > 0:
        return None, 0
    vals = []
    for k in range(len(S)):
        if ok[k].all() and ok[k].sum() >= min_samples:
            sel = slice(k * S.shape[1], (k + 1) * S.shape[1])
            x = img[v[sel], u[sel]].reshape(-1, 3)
            if lut is not None:
                x = lut[x]
                x = x[x.max(1) < SATURATED]
            if len(x):
                vals.append(x)
    if not vals:
        return None, 0
    white = np.concatenate(vals).mean(0)
    return (white, len(vals)) if np.all(white > 1e-4) else (None, 0)


def calibrate(rgb: np.ndarray, white: np.ndarray) -> np.ndarray:
    """Divide an (H, W, 3) frame by its reference white per channel -> float32."""
    white = np.asarray(white, np.float64)
    if np.any(white <= 0):
        raise ValueError(f"reference white {white} has a non-positive channel (a saturated or black circle?)")
    return (np.asarray(rgb, np.float32) / white.astype(np.float32)).astype(np.float32)
