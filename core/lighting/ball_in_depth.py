"""The mirror ball found again in each depth frame (§4.3, made per frame).

A pixel's mirror direction depends on where the ball sits relative to the camera: an
error of e across the view turns the ball's normals by e / r and the reflections by
twice that (0.7 mm on a 5 cm ball: 1.6 degrees, more than a texel of the 2 x 128² map).
Tracking leaves about that much. The ball's own depth pixels pin its centre in the
camera frame far better (thousands of samples on a known sphere), so each frame's
position relative to the ball comes from them and only the rotation from tracking.
The radius is the median of per-frame free fits when the depth is clean enough: the
fused surface, eroded by the TSDF at the ball's rim, reads it about 0.6% small, but a free
fit to one frame's cap reads it small too, by a bias that grows with the depth noise
(0.1% at 0.5 mm RMS, 1% at 1.5 mm on a 5 cm ball at 0.55 m), so noisier depth keeps the
fused radius.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_PIXELS = 200
MAX_RMS_FOR_RADIUS_M = 0.00075


@dataclass(frozen=True)
class BallInFrame:
    """centre_m (3,) in the depth camera's frame; radius_m; rms_m of the kept pixels'
    distances to the sphere; n pixels kept."""

    centre_m: np.ndarray
    radius_m: float
    rms_m: float
    n: int


def ball_points(depth_m: np.ndarray, K_depth: np.ndarray, centre_pred_m: np.ndarray, radius_m: float,
                inner: float = 0.9) -> np.ndarray:
    """Camera-frame points (M, 3) of the depth pixels inside ``inner`` x the ball's predicted
    image disc (the rim, where depth mixes ball and background, is left out)."""
    c = np.asarray(centre_pred_m, np.float64)
    if c[2] <= radius_m:
        return np.zeros((0, 3))
    h, w = depth_m.shape
    u0, v0 = K_depth[0, 0] * c[0] / c[2] + K_depth[0, 2], K_depth[1, 1] * c[1] / c[2] + K_depth[1, 2]
    rp = inner * K_depth[0, 0] * radius_m / c[2]
    ua, ub = int(max(0, np.floor(u0 - rp))), int(min(w, np.ceil(u0 + rp) + 1))
    va, vb = int(max(0, np.floor(v0 - rp))), int(min(h, np.ceil(v0 + rp) + 1))
    if ua >= ub or va >= vb:
        return np.zeros((0, 3))
    uu, vv = np.meshgrid(np.arange(ua, ub), np.arange(va, vb))
    z = depth_m[va:vb, ua:ub]
    m = ((uu - u0) ** 2 + (vv - v0) ** 2 < rp * rp) & (z > 0) & np.isfinite(z)
    z = z[m]
    return np.stack([(uu[m] - K_depth[0, 2]) / K_depth[0, 0] * z, (vv[m] - K_depth[1, 2]) / K_depth[1, 1] * z, z], 1)


def fit_ball(points_m: np.ndarray, centre0_m: np.ndarray, radius_m: float, free_radius: bool = False,
             iters: int = 8, clip_m: float = 0.006) -> BallInFrame | None:
    """Gauss-Newton fit of a sphere to points (M, 3) from centre0 (3,), the radius fixed at
    radius_m or free; points farther than max(clip_m, 3 x the median residual) from the
    current sphere are left out each step. None with fewer than MIN_PIXELS points."""
    P = np.asarray(points_m, np.float64)
    if len(P) < MIN_PIXELS:
        return None
    x = np.r_[np.asarray(centre0_m, np.float64), float(radius_m)]
    for _ in range(iters):
        d = P - x[:3]
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        res = dist - x[3]
        keep = np.abs(res) < max(clip_m, 3.0 * float(np.median(np.abs(res))))
        if keep.sum() < MIN_PIXELS:
            return None
        J = -d[keep] / dist[keep, None]
        if free_radius:
            J = np.concatenate([J, -np.ones((len(J), 1))], 1)
        step = np.linalg.lstsq(J, res[keep], rcond=None)[0]
        x[: len(step)] -= step
    res = np.linalg.norm(P - x[:3], axis=1) - x[3]
    keep = np.abs(res) < max(clip_m, 3.0 * float(np.median(np.abs(res))))
    return BallInFrame(x[:3].copy(), float(x[3]), float(np.sqrt((res[keep] ** 2).mean())), int(keep.sum()))


def T_board_cam_on_ball(T_board_cam: np.ndarray, centre_board: np.ndarray, centre_cam: np.ndarray) -> np.ndarray:
    """The pose (4, 4) with T_board_cam's rotation, moved so that the ball measured at
    centre_cam (3,) in this camera lands on centre_board (3,)."""
    T = np.array(T_board_cam, np.float64)
    T[:3, 3] = np.asarray(centre_board, np.float64) - T[:3, :3] @ np.asarray(centre_cam, np.float64)
    return T


def ball_radius(free_fits: list[BallInFrame], radius_fused_m: float, min_frames: int = 3,
                max_rms_m: float = MAX_RMS_FOR_RADIUS_M) -> float:
    """The median radius of per-frame free fits within 10% of the fused radius, or the
    fused radius when fewer than min_frames fit or their median residual exceeds max_rms_m."""
    ok = [b for b in free_fits if b is not None and abs(b.radius_m - radius_fused_m) < 0.1 * radius_fused_m]
    if len(ok) < min_frames or float(np.median([b.rms_m for b in ok])) > max_rms_m:
        return float(radius_fused_m)
    return float(np.median([b.radius_m for b in ok]))
