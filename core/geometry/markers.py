"""The marker board (§4.1): four white circles on black define the board frame and the box.

Detection works on an IR or RGB image: bright, filled, elliptical blobs, with centres
taken as intensity-weighted centroids (sub-pixel). The board pose needs metric scale,
so it comes from depth: a plane is fitted to the measured depth around the circles,
each circle centre's viewing ray is cut with that plane, and the four 3-D centres are
matched rigidly (Kabsch) to ``meta["markers"]["centers_m"]``.

Ordering: the detected circles are taken counter-clockwise about the board normal, as
the layout's are. A square layout is symmetric under quarter turns, so the circles
alone cannot say which one is circle 1. The labelling is then the one closest to a
previous pose when one is given (tracking keeps it consistent along a scan), else the
one that puts the camera on the board's -y side: a user facing the board with circles
1 and 2 on the far edge. Sessions that share one environment capture must start from
the same side. A non-square layout is labelled by the fit residual alone.

Board frame (recording format): origin at the centre of the circles, z up (toward the
camera), x toward circle 1's side. The capture box is ``box_m`` (x, y, z) centred on
the origin, standing on the board.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np


@dataclass
class Circle:
    center_px: np.ndarray      # (2,) col, row, sub-pixel
    axes_px: tuple[float, float]
    area_px: float


@dataclass
class BoardPose:
    T_board_cam: np.ndarray    # (4, 4)
    centers_cam: np.ndarray    # (4, 3) metres, in the layout's order 1..4
    centers_px: np.ndarray     # (4, 2) col, row, in the layout's order
    residual_m: float          # RMS of the rigid fit of the four centres
    plane_rms_m: float         # RMS distance of the depth samples to the fitted plane


class MarkerError(ValueError):
    """The board could not be found or measured in a frame."""


# ---------------------------------------------------------------- detection

def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return img.astype(np.float32)


def detect_circles(image: np.ndarray, min_area_px: float = 20.0, max_area_frac: float = 0.05,
                   blur_px: float = 1.5) -> list[Circle]:
    """Bright filled ellipses in an IR (H, W) or RGB (H, W, 3) image, largest first.

    The image is smoothed first (the Kinect's IR shows the emitter's speckle), split by
    Otsu's threshold, and each blob is kept when an ellipse fits its outline
    (filled area within 15% of the ellipse's, axis ratio above 0.2).
    """
    import cv2

    g = _gray(image)
    lo, hi = np.percentile(g, [1, 99.9])
    if hi - lo <= 0:
        return []
    g8 = np.clip((g - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8)
    if blur_px > 0:
        g8 = cv2.GaussianBlur(g8, (0, 0), blur_px)
    thr, bw = cv2.threshold(g8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    max_area = max_area_frac * g.size
    out = []
    gf = g8.astype(np.float32)
    for c in contours:
        area = cv2.contourArea(c)
        if not (min_area_px <= area <= max_area) or len(c) < 6:
            continue
        (cx, cy), (a, b), _ = cv2.fitEllipse(c)
        if min(a, b) <= 0 or min(a, b) / max(a, b) < 0.2:
            continue
        ell_area = np.pi * a * b / 4
        if not 0.85 <= area / ell_area <= 1.15:
            continue
        # Intensity-weighted centroid above the threshold, in a slightly grown window:
        # unbiased for an evenly lit disc and finer than the outline's ellipse fit.
        x0, y0, w, h = cv2.boundingRect(c)
        pad = 3
        xa, ya = max(0, x0 - pad), max(0, y0 - pad)
        xb, yb = min(g.shape[1], x0 + w + pad), min(g.shape[0], y0 + h + pad)
        win = np.clip(gf[ya:yb, xa:xb] - thr, 0, None)
        mask = np.zeros_like(win, np.uint8)
        cv2.drawContours(mask, [c - [xa, ya]], -1, 1, thickness=-1)
        win *= cv2.dilate(mask, np.ones((5, 5), np.uint8))
        m = win.sum()
        if m <= 0:
            continue
        yy, xx = np.mgrid[ya:yb, xa:xb]
        center = np.array([(win * xx).sum() / m, (win * yy).sum() / m])
        out.append(Circle(center, (float(a), float(b)), float(area)))
    out.sort(key=lambda c: -c.area_px)
    return out


# ---------------------------------------------------------------- geometry helpers

def fit_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid T (4, 4) with dst ~ R src + t (Kabsch). src, dst: (N, 3)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ S @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def _fit_plane(P: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Plane through points (N, 3): unit normal n, offset c (n.p = c), RMS distance."""
    c0 = P.mean(0)
    _, _, Vt = np.linalg.svd(P - c0, full_matrices=False)
    n = Vt[2]
    d = (P - c0) @ n
    return n, float(n @ c0), float(np.sqrt((d * d).mean()))


def _rays(px: np.ndarray, K: np.ndarray) -> np.ndarray:
    px = np.atleast_2d(px)
    return np.stack([(px[:, 0] - K[0, 2]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(px))], 1)


def _ccw_order(P: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Indices of points (k, 3) counter-clockwise about the axis n."""
    c = P.mean(0)
    e1 = P[0] - c
    e1 -= n * (e1 @ n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ang = np.arctan2((P - c) @ e2, (P - c) @ e1)
    return np.argsort(ang)


# ---------------------------------------------------------------- the board pose

def board_pose(circles_px: np.ndarray, K_img: np.ndarray, depth_m: np.ndarray, K_depth: np.ndarray,
               markers_meta: dict, T_depth_img: np.ndarray | None = None,
               T_board_cam_hint: np.ndarray | None = None, frame: str = "") -> BoardPose:
    """Board pose from circle centres seen in one image and the depth map of the same instant.

    circles_px: (k >= 4, 2) candidate centres (col, row) in the image with intrinsics K_img.
    depth_m: (Hd, Wd) metres on the depth grid (K_depth); T_depth_img (4, 4) maps the
    image camera's coordinates to the depth camera's (identity for IR; T_depth_rgb for RGB).
    Returns the pose of the image camera, T_board_cam. Raises MarkerError naming ``frame``.
    """
    layout = np.asarray(markers_meta["centers_m"], np.float64)
    if layout.shape != (4, 2):
        raise MarkerError(f"markers.centers_m must hold four (x, y) centres, got shape {layout.shape}")
    r_m = float(markers_meta["radius_m"])
    L = np.concatenate([layout, np.zeros((4, 1))], 1)
    T_di = np.eye(4) if T_depth_img is None else np.asarray(T_depth_img, np.float64)
    cand = np.asarray(circles_px, np.float64)
    if len(cand) < 4:
        raise MarkerError(f"{frame}: found {len(cand)} of the 4 white circles")
    D = np.asarray(depth_m, np.float32)
    hd, wd = D.shape
    vv, uu = np.mgrid[0:hd, 0:wd]
    best = None
    side = np.linalg.norm(L[0] - L[2])
    for combo in combinations(range(min(len(cand), 8)), 4):
        px = cand[list(combo)]
        try:
            pose = _pose_from_four(px, K_img, D, K_depth, T_di, L, r_m, uu, vv, T_board_cam_hint)
        except MarkerError:
            continue
        if best is None or pose.residual_m < best.residual_m:
            best = pose
    if best is None:
        raise MarkerError(f"{frame}: no four circles with depth readings make a board")
    if best.residual_m > max(0.005, 0.03 * side):
        raise MarkerError(f"{frame}: the circles found do not match markers.centers_m "
                          f"(rigid-fit residual {best.residual_m * 1000:.1f} mm); check the layout in recording.json")
    return best


def _pose_from_four(px, K_img, D, K_depth, T_di, L, r_m, uu, vv, hint) -> BoardPose:
    rays_img = _rays(px, K_img)
    # Circle centres on the depth grid (rough: at the depth of the median reading there).
    z_guess = np.median(D[D > 0]) if (D > 0).any() else 1.0
    P_img = rays_img * z_guess
    P_dep = P_img @ T_di[:3, :3].T + T_di[:3, 3]
    uv_d = P_dep[:, :2] / P_dep[:, 2:3] * [K_depth[0, 0], K_depth[1, 1]] + K_depth[:2, 2]
    # Depth samples in a disc of twice the circle radius around each centre.
    pts = []
    for k in range(4):
        rad_px = 2.0 * r_m * K_depth[0, 0] / z_guess
        sel = ((uu - uv_d[k, 0]) ** 2 + (vv - uv_d[k, 1]) ** 2 <= rad_px ** 2) & (D > 0)
        if sel.sum() < 10:
            raise MarkerError("no depth around a circle")
        z = D[sel]
        pts.append(np.stack([(uu[sel] - K_depth[0, 2]) / K_depth[0, 0] * z,
                             (vv[sel] - K_depth[1, 2]) / K_depth[1, 1] * z, z], 1))
    P = np.concatenate(pts)
    n, c, rms = _fit_plane(P)
    # One pass of outlier rejection (an object edge or a hand in a disc).
    d = np.abs(P @ n - c)
    keep = d < max(3 * rms, 0.003)
    n, c, rms = _fit_plane(P[keep])
    # Plane into the image camera's coordinates, normal toward the camera.
    R, t = T_di[:3, :3], T_di[:3, 3]
    n_img = R.T @ n
    c_img = c - n @ t
    if c_img > 0:
        n_img, c_img = -n_img, -c_img
    s = c_img / (rays_img @ n_img)
    if np.any(s <= 0):
        raise MarkerError("circle rays miss the board plane")
    C = rays_img * s[:, None]
    # With c < 0 the normal points from the board toward the camera: the board's +z.
    order = _ccw_order(C, n_img)
    lay_order = _ccw_order(L, np.array([0.0, 0.0, 1.0]))
    cands = []
    for shift in range(4):
        idx = np.empty(4, int)
        idx[lay_order] = order[np.roll(np.arange(4), shift)]
        T_cam_board = fit_rigid(L, C[idx])
        res = np.sqrt((((L @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]) - C[idx]) ** 2).sum(1).mean())
        cands.append((res, idx, np.linalg.inv(T_cam_board)))
    rmin = min(c[0] for c in cands)
    tied = [c for c in cands if c[0] <= rmin + 0.002]
    if hint is not None:
        Rh = np.asarray(hint)[:3, :3]
        pick = max(tied, key=lambda c: np.trace(c[2][:3, :3].T @ Rh))
    else:
        # Camera on the board's -y side: its board-frame position has the most negative y.
        pick = min(tied, key=lambda c: c[2][1, 3])
    res, idx, T_board_cam = pick
    return BoardPose(T_board_cam, C[idx], px[idx], float(res), float(rms))


# ---------------------------------------------------------------- the capture box

def box_mask(points_board: np.ndarray, box_m, z_min_m: float = 0.0) -> np.ndarray:
    """(N,) bool: points (N, 3) inside the capture box (x, y centred on the origin, z from z_min_m)."""
    b = np.asarray(box_m, np.float64)
    P = np.asarray(points_board)
    return ((np.abs(P[:, 0]) <= b[0] / 2) & (np.abs(P[:, 1]) <= b[1] / 2)
            & (P[:, 2] > z_min_m) & (P[:, 2] <= b[2]))


def crop_mesh(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep faces whose three vertices are kept; drop unused vertices. -> (V', 3), (F', 3) int32."""
    f = np.asarray(faces)
    fk = f[keep[f].all(1)]
    used = np.unique(fk)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(vertices)[used], remap[fk].astype(np.int32)


def box_overflow(vertices_board: np.ndarray, box_m, z_min_m: float, margin_m: float = 0.03) -> float:
    """Fraction of the surface standing on the board just outside the box (in a band of
    ``margin_m`` around its sides): large when the object pokes out of the box."""
    b = np.asarray(box_m, np.float64)
    P = np.asarray(vertices_board)
    above = (P[:, 2] > max(z_min_m, 0.01)) & (P[:, 2] <= b[2])
    ax, ay = np.abs(P[:, 0]), np.abs(P[:, 1])
    inside = above & (ax <= b[0] / 2) & (ay <= b[1] / 2)
    band = above & ~inside & (ax <= b[0] / 2 + margin_m) & (ay <= b[1] / 2 + margin_m)
    tot = inside.sum() + band.sum()
    return float(band.sum() / tot) if tot else 0.0
