"""RGB white calibration (§4.2).

The calibrated positions of the white circles are projected into each RGB frame; the
pixels they cover are averaged into a reference white, and the frame is divided by it
per channel. That removes colour shifts and exposure changes from frame to frame. A
frame where no circle is in view gets no reference and is reported.
"""
from __future__ import annotations

import numpy as np

from ..geometry.registration import project_visible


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
                    min_samples: int = 20, lut: np.ndarray | None = None, depth_m: np.ndarray | None = None,
                    K_depth: np.ndarray | None = None, T_rgb_depth: np.ndarray | None = None,
                    min_visible: float = 0.9) -> tuple[np.ndarray | None, int]:
    """Mean colour of the circles in an RGB frame.

    img: (H, W, 3) linear float, or uint8 codes with ``lut`` (256,) their linear values in
    [0, 1] (only the sampled codes are converted, and clipped samples, SATURATED, are left
    out); T_board_rgb (4, 4); K_rgb (3, 3).
    depth_m: (Hd, Wd) the depth frame of the same instant (K_depth, and T_rgb_depth (4, 4)
    mapping depth-camera to RGB-camera coordinates), to keep out circle samples that
    something stands in front of: the scanned object or the ball seen in front of a circle
    would otherwise read as a dark, coloured "white" and mis-scale the whole frame.
    A circle counts when all of its samples land inside the image in front of the camera
    and, with depth, at least ``min_visible`` of them are seen on the board (only those
    are averaged: depth holes hide a few).
    Returns (white (3,) or None when no circle is in view, number of circles used).
    """
    S = circle_samples(markers_meta)
    T = np.asarray(T_board_rgb, np.float64)
    # The board must face the camera (seen from above).
    if T[2, 2] > 0:
        return None, 0
    pts = S.reshape(-1, 3)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), pts.shape)
    in_image, pix = project_visible(pts, up, T, K_rgb, img.shape[:2], splat_px=1)
    seen = in_image
    if depth_m is not None:
        seen, pix = project_visible(pts, up, T, K_rgb, img.shape[:2], depth_m=depth_m, K_depth=K_depth,
                                    T_cam_depth=T_rgb_depth)
    n_per = S.shape[1]
    whole = np.bincount(in_image // n_per, minlength=len(S)) == n_per
    circle = seen // n_per
    n_seen = np.bincount(circle, minlength=len(S))
    vals = []
    for k in range(len(S)):
        if whole[k] and n_seen[k] >= max(min_samples, min_visible * n_per):
            uv = pix[circle == k]
            x = img[uv[:, 1], uv[:, 0]].reshape(-1, 3)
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
