"""The mirror ball to an environment map (§4.3).

Each RGB pixel whose ray meets the fitted sphere sees the environment in the mirror
direction r = d - 2 (d . n) n. Its (white-calibrated) value updates the texel of r in the
two-square sphere map (``core.sphere_map``: 2 x 128 x 128, board frame) as a running
weighted average with weight wo . n [LKG*03], which discounts grazing views where the
ball's reflection is stretched and least reliable.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..sphere_map import sphere_to_squares, squares_to_equirect, texel_index


@dataclass
class EnvAccumulator:
    """Weighted sums over the 2 x R x R texels, per colour channel: a raw Bayer pixel
    adds to its own channel only, so no demosaicing blurs the ball's sharp reflections."""

    res: int = 128
    sum_w: np.ndarray = field(default=None)       # (2 * R * R, 3)
    sum_wl: np.ndarray = field(default=None)      # (2 * R * R, 3)

    def __post_init__(self):
        n = 2 * self.res * self.res
        if self.sum_w is None:
            self.sum_w = np.zeros((n, 3), np.float64)
        if self.sum_wl is None:
            self.sum_wl = np.zeros((n, 3), np.float64)

    def add(self, directions: np.ndarray, radiance: np.ndarray, weight: np.ndarray) -> None:
        """Directions (M, 3) board frame, radiance (M, 3), weight (M,) for every channel or
        (M, 3) per channel (0 where a sample holds no value of that channel)."""
        face, uv = sphere_to_squares(directions)
        t = face * self.res * self.res + texel_index(uv, self.res)
        w = np.broadcast_to(np.asarray(weight, np.float64).reshape(len(t), -1), (len(t), 3))
        n = len(self.sum_w)
        for c in range(3):
            self.sum_w[:, c] += np.bincount(t, w[:, c], n)
            self.sum_wl[:, c] += np.bincount(t, w[:, c] * radiance[:, c], n)

    def squares(self) -> tuple[np.ndarray, np.ndarray]:
        """(env (2, R, R, 3) float32, each channel's unseen texels filled from its seen ones,
        weight (2, R, R) float32: the least of the channels' weights, 0 where one is unseen)."""
        R = self.res
        w = self.sum_w.reshape(2, R, R, 3)
        mean = self.sum_wl.reshape(2, R, R, 3) / np.where(w > 0, w, 1)
        env = np.stack([np.concatenate([fill_holes(mean[f, ..., c:c + 1], w[f, ..., c] > 0) for c in range(3)], -1)
                        for f in (0, 1)])
        return env.astype(np.float32), w.min(-1).astype(np.float32)


def fill_holes(img: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Fill unseen texels of one square (R, R, C) by push-pull: averages of the seen texels
    at coarser scales, so a hole takes the colour of its surroundings."""
    if seen.all() or not seen.any():
        return img if seen.any() else np.zeros_like(img)
    levels = [(img * seen[..., None], seen.astype(np.float64))]
    while levels[-1][1].shape[0] > 1:
        v, w = levels[-1]
        h = v.shape[0] // 2
        v2 = v[:2 * h, :2 * h].reshape(h, 2, h, 2, -1).sum((1, 3))
        w2 = w[:2 * h, :2 * h].reshape(h, 2, h, 2).sum((1, 3))
        levels.append((v2, w2))
    fill = levels[-1][0] / np.maximum(levels[-1][1], 1e-12)[..., None]
    for v, w in reversed(levels[:-1]):
        up = np.repeat(np.repeat(fill, 2, 0), 2, 1)[: v.shape[0], : v.shape[1]]
        fill = np.where(w[..., None] > 0, v / np.maximum(w, 1e-12)[..., None], up)
    return np.where(seen[..., None], img, fill)


def ball_pixels(T_board_cam: np.ndarray, K: np.ndarray, shape: tuple[int, int], center_board: np.ndarray,
                radius_m: float, depth_cam: np.ndarray | None = None,
                occluder_tol_m: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels whose rays meet the ball, with the mirror direction and the weight wo . n.

    Returns flat pixel indices (M,), reflection directions (M, 3) in the board frame and
    weights (M,). ``depth_cam`` (H, W) metres in this camera's grid, if given, drops
    pixels where something (a hand) stands in front of the ball.
    """
    h, w = shape
    R, o = T_board_cam[:3, :3], T_board_cam[:3, 3]
    c = np.asarray(center_board, np.float64)
    # Only the ball's bounding square in the image needs rays.
    cc = R.T @ (c - o)
    if cc[2] <= radius_m:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    rpx = K[0, 0] * radius_m / np.sqrt(max(cc[2] ** 2 - radius_m ** 2, 1e-12)) * 1.2 + 2
    u0, v0 = K[0, 0] * cc[0] / cc[2] + K[0, 2], K[1, 1] * cc[1] / cc[2] + K[1, 2]
    ua, ub = int(max(0, np.floor(u0 - rpx))), int(min(w, np.ceil(u0 + rpx) + 1))
    va, vb = int(max(0, np.floor(v0 - rpx))), int(min(h, np.ceil(v0 + rpx) + 1))
    if ua >= ub or va >= vb:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    uu, vv = np.meshgrid(np.arange(ua, ub), np.arange(va, vb))
    ray = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones(uu.shape)], -1).reshape(-1, 3)
    d = ray @ R.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    oc = o - c
    b = d @ oc
    disc = b * b - (oc @ oc - radius_m ** 2)
    hit = disc > 0
    t = -b[hit] - np.sqrt(disc[hit])
    d = d[hit]
    p = o + d * t[:, None]
    n = (p - c) / radius_m
    cos = -(d * n).sum(1)
    refl = d + 2 * cos[:, None] * n
    flat = (vv.reshape(-1) * w + uu.reshape(-1))[hit]
    keep = cos > 0
    if depth_cam is not None:
        z_ball = t * (d @ R[:, 2])
        z_meas = np.asarray(depth_cam).reshape(-1)[flat]
        keep &= ~((z_meas > 0) & (z_meas < z_ball - occluder_tol_m))
    return flat[keep], refl[keep], cos[keep]


def equirect(env_squares: np.ndarray, height: int = 256, width: int = 512) -> np.ndarray:
    """(2, R, R, 3) -> (H, W, 3) float32 equirectangular map (recording-format convention)."""
    return squares_to_equirect(env_squares, height, width).astype(np.float32)


def squares_image(env_squares: np.ndarray) -> np.ndarray:
    """(2, R, R, 3) -> (R, 2R, 3): the two squares side by side (upper hemisphere left)."""
    return np.concatenate([env_squares[0], env_squares[1]], 1)


def squares_from_image(img: np.ndarray) -> np.ndarray:
    """Inverse of :func:`squares_image`."""
    R = img.shape[0]
    if img.ndim != 3 or img.shape[1] != 2 * R:
        raise ValueError(f"an environment squares image must be (R, 2R, 3), got {img.shape}")
    return np.stack([img[:, :R], img[:, R:]]).astype(np.float32)
