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
    area_px: float             # the disc's area (at half its contrast), not the thresholded blob's


@dataclass
class BoardPose:
    T_board_cam: np.ndarray    # (4, 4)
    centers_cam: np.ndarray    # (4, 3) metres, in the layout's order 1..4 (a circle not seen: from the fit)
    centers_px: np.ndarray     # (4, 2) col, row, in the layout's order
    residual_m: float          # RMS of the rigid fit of the centres seen
    plane_rms_m: float         # RMS distance of the depth samples to the fitted plane


class MarkerError(ValueError):
    """The board could not be found or measured in a frame."""


# ---------------------------------------------------------------- detection

def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return img.astype(np.float32)


def _local_contrast(g: np.ndarray, blur_px: float, background_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(smoothed image, ratio to its local background), both (H, W) float32.

    The background is a grey-scale opening wider than any circle, taken at quarter
    resolution (a 61-pixel opening at full size costs more than the rest of detection).
    White paper on black paper keeps about the same ratio at any distance, tilt or
    emitter falloff, where a global threshold loses the far, grazing circles next to a
    near, bright one.
    """
    import cv2

    gb = cv2.GaussianBlur(g, (0, 0), blur_px) if blur_px > 0 else g
    h, w = g.shape
    small = cv2.resize(gb, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)
    k = max(3, background_px // 4) | 1
    bg = cv2.morphologyEx(small, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    bg = cv2.resize(cv2.blur(bg, (3, 3)), (w, h), interpolation=cv2.INTER_LINEAR)
    # A floor keeps the black background (and IR's dark areas) from dividing by ~0: the
    # image is scaled to its 99.9th percentile, and sensor noise on black stays below 3 % of it.
    floor = max(0.1 * float(np.median(gb)), 0.03)
    return gb, gb / np.maximum(bg, floor)


def detect_circles(image: np.ndarray, min_area_px: float = 30.0, max_area_frac: float = 0.05,
                   blur_px: float = 2.0, min_contrast: float = 1.8, background_px: int = 61) -> list[Circle]:
    """Bright filled ellipses in an IR (H, W) or RGB (H, W, 3) image, largest first.

    The image is smoothed first (the Kinect's IR shows the emitter's speckle); a pixel
    is "white" where it is ``min_contrast`` times brighter than its local background
    (``_local_contrast``), and each blob is kept when an ellipse fits its outline
    (filled area within 20% of the ellipse's, axis ratio above 0.2). Centres are
    contrast-weighted centroids over the blob, which are unbiased for an evenly lit disc
    and finer than the outline's ellipse fit. Callers must expect false blobs
    (highlights, bright texture): the board fit and the tracker's gating reject them.
    """
    import cv2

    g = _gray(image)
    lo, hi = np.percentile(g, [1, 99.9])
    if hi - lo <= 0:
        return []
    gb, ratio = _local_contrast((g - lo) / (hi - lo), blur_px, background_px)
    bw = (ratio > min_contrast).astype(np.uint8)
    contours, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    max_area = max_area_frac * g.size
    weight = np.clip(ratio - 0.5 * (1.0 + min_contrast), 0, None)
    out = []
    for c in contours:
        area = cv2.contourArea(c)
        if not (min_area_px <= area <= max_area) or len(c) < 6:
            continue
        _, (a, b), _ = cv2.fitEllipse(c)
        if min(a, b) <= 0 or min(a, b) / max(a, b) < 0.2:
            continue
        if not 0.8 <= area / (np.pi * a * b / 4) <= 1.2:
            continue
        x0, y0, w, h = cv2.boundingRect(c)
        pad = 3
        xa, ya = max(0, x0 - pad), max(0, y0 - pad)
        xb, yb = min(g.shape[1], x0 + w + pad), min(g.shape[0], y0 + h + pad)
        mask = np.zeros((yb - ya, xb - xa), np.uint8)
        cv2.drawContours(mask, [c - [xa, ya]], -1, 1, thickness=-1)
        near = cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0
        win = weight[ya:yb, xa:xb] * near
        m = win.sum()
        if m <= 0:
            continue
        yy, xx = np.mgrid[ya:yb, xa:xb]
        center = np.array([(win * xx).sum() / m, (win * yy).sum() / m])
        # The blob's outline lies where the blurred edge crosses the threshold, outside
        # the disc; the disc's own area is where the contrast is half its plateau.
        r = ratio[ya:yb, xa:xb][near]
        half = 1.0 + 0.5 * (np.percentile(r, 90) - 1.0)
        out.append(Circle(center, (float(a), float(b)), float((r > half).sum())))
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


def mean_rigid(T: np.ndarray) -> np.ndarray:
    """The rigid transform (4, 4) nearest to a set (n, 4, 4) of nearby ones: mean
    translation, and the rotation nearest to the mean rotation matrix (chordal mean)."""
    T = np.asarray(T, np.float64)
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(0))
    out = np.eye(4)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out[:3, 3] = T[:, :3, 3].mean(0)
    return out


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

    circles_px: (k >= 3, 2) candidate centres (col, row) in the image with intrinsics K_img;
    four of them are used when four make a board, else three.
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
    if len(cand) < 3:
        raise MarkerError(f"{frame}: found {len(cand)} of the 4 white circles (3 are needed)")
    D = np.asarray(depth_m, np.float32)
    cand = cand[:8]
    discs = _disc_points(cand, K_img, D, K_depth, T_di, r_m)
    # Combinations whose rough 3-D centres (ray at each disc's median depth) cannot be part
    # of the layout are skipped before any plane is fitted.
    rough = {k: _rays(cand[k], K_img)[0] * P[:, 2].mean() for k, P in discs.items()}
    best, misfit = None, None
    side = np.linalg.norm(L[0] - L[2])
    # Three circles and the plane fix the board as well as four (the right-angle corner
    # names the rest); they are tried only when no four make a board (one hidden or out of view).
    for size in (4, 3):
        subsets = [np.sort(_pair_distances(L[list(j)])) for j in combinations(range(4), size)]
        for combo in combinations(sorted(discs), size):
            d = np.sort(_pair_distances(np.array([rough[k] for k in combo])))
            off = min(float(np.max(np.abs(d - ref) / ref)) for ref in subsets)
            if off > 0.25:
                misfit = off if misfit is None else min(misfit, off)
                continue
            try:
                pose = _pose_from_circles(cand[list(combo)], K_img, [discs[k] for k in combo], T_di, L,
                                          T_board_cam_hint)
            except MarkerError:
                continue
            if best is None or pose.residual_m < best.residual_m:
                best = pose
        if best is not None and best.residual_m <= max(0.005, 0.03 * side):
            break
    if best is None and misfit is not None:
        raise MarkerError(f"{frame}: the circles found do not match markers.centers_m (their spacing is "
                          f"{misfit:.0%} off at best); check the layout in recording.json")
    if best is None:
        raise MarkerError(f"{frame}: no three or four circles with depth readings make a board")
    if best.residual_m > max(0.005, 0.03 * side):
        raise MarkerError(f"{frame}: the circles found do not match markers.centers_m "
                          f"(rigid-fit residual {best.residual_m * 1000:.1f} mm); check the layout in recording.json")
    return best


def _pair_distances(P: np.ndarray) -> np.ndarray:
    """The distances between each pair of points (k, 3), (k (k - 1) / 2,)."""
    return np.linalg.norm(P[:, None] - P[None], axis=2)[np.triu_indices(len(P), 1)]


def _disc_points(cand: np.ndarray, K_img, D, K_depth, T_di, r_m: float) -> dict[int, np.ndarray]:
    """Depth-camera points (n, 3) in a disc of twice the circle radius around each
    candidate centre (k, 2), keyed by candidate; candidates with too few readings are left out.

    The centres are carried to the depth grid at the median depth of the frame (the
    board fills most of it), close enough for a disc twice the circle's size.
    """
    z_guess = float(np.median(D[D > 0])) if (D > 0).any() else 1.0
    P_dep = _rays(cand, K_img) * z_guess @ T_di[:3, :3].T + T_di[:3, 3]
    uv_d = P_dep[:, :2] / P_dep[:, 2:3] * [K_depth[0, 0], K_depth[1, 1]] + K_depth[:2, 2]
    rad_px = 2.0 * r_m * K_depth[0, 0] / z_guess
    hd, wd = D.shape
    out = {}
    for k, (cu, cv) in enumerate(uv_d):
        c0, c1 = int(max(0, np.floor(cu - rad_px))), int(min(wd, np.ceil(cu + rad_px) + 1))
        r0, r1 = int(max(0, np.floor(cv - rad_px))), int(min(hd, np.ceil(cv + rad_px) + 1))
        if c0 >= c1 or r0 >= r1:
            continue
        v, u = np.mgrid[r0:r1, c0:c1]
        d = D[r0:r1, c0:c1]
        sel = ((u - cu) ** 2 + (v - cv) ** 2 <= rad_px ** 2) & (d > 0)
        if sel.sum() < 10:
            continue
        z = d[sel]
        out[k] = np.stack([(u[sel] - K_depth[0, 2]) / K_depth[0, 0] * z,
                           (v[sel] - K_depth[1, 2]) / K_depth[1, 1] * z, z], 1)
    return out


def _pose_from_circles(px, K_img, pts: list, T_di, L, hint) -> BoardPose:
    """The board from k = 3 or 4 circle centres px (k, 2) and the depth points around them."""
    k = len(px)
    rays_img = _rays(px, K_img)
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
    # With c < 0 the normal points from the board toward the camera: the board's +z. Any
    # k corners of the layout are consecutive counter-clockwise, so, starting the detected
    # circles' counter-clockwise order at the right one (after the gap, for three), the
    # m-th is the layout's (shift + m)-th for one of four shifts.
    ccw = _ccw_order(C, n_img)
    lay_order = _ccw_order(L, np.array([0.0, 0.0, 1.0]))
    cands = []
    for start in range(1 if k == 4 else k):
        order = np.roll(ccw, -start)
        for shift in range(4):
            lab = lay_order[(shift + np.arange(k)) % 4]
            T_cam_board = fit_rigid(L[lab], C[order])
            res = np.sqrt((((L[lab] @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]) - C[order]) ** 2).sum(1).mean())
            cands.append((res, lab, order, T_cam_board))
    rmin = min(c[0] for c in cands)
    tied = [c for c in cands if c[0] <= rmin + 0.002]
    if hint is not None:
        Rh = np.asarray(hint)[:3, :3]
        pick = max(tied, key=lambda c: np.trace(np.linalg.inv(c[3])[:3, :3].T @ Rh))
    else:
        # The depth camera on the board's -y side: its board-frame position has the most
        # negative y. (The depth camera's, not the image's: a colour camera 2.5 cm to its side
        # sees the board from a few degrees off, enough to cross the rule's edge.)
        pick = min(tied, key=lambda c: (np.linalg.inv(c[3]) @ np.linalg.inv(T_di))[1, 3])
    res, lab, order, T_cam_board = pick
    # All four centres in the layout's order: measured where seen, from the fit where not.
    centers = L @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    centers[lab] = C[order]
    uv = centers[:, :2] / centers[:, 2:3] * [K_img[0, 0], K_img[1, 1]] + K_img[:2, 2]
    uv[lab] = px[order]
    return BoardPose(np.linalg.inv(T_cam_board), centers, uv, float(res), float(rms))


def match_circles(centers_px: np.ndarray, K_img: np.ndarray, T_board_cam: np.ndarray, markers_meta: dict,
                  areas_px: np.ndarray | None = None, max_gate_px: float = 40.0,
                  area_tolerance: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Detected centres (k, 2) matched to the layout's circles as a pose predicts them.

    Each circle in front of the camera is projected with T_board_cam (4, 4) and K_img;
    the nearest unused detection within the gate (a third of the smallest distance
    between projected circles, at most ``max_gate_px``) is taken. With the blobs' areas
    (k,), a match whose area is not within ``area_tolerance`` of the projected disc's is
    dropped: a circle cut by an occluding edge or the image border has a shifted centroid.
    Returns (labels (m,) int, centres (m, 2)) for the m circles matched.
    """
    C = np.asarray(centers_px, np.float64).reshape(-1, 2)
    layout = np.asarray(markers_meta["centers_m"], np.float64)
    X = np.concatenate([layout, np.zeros((len(layout), 1)), np.ones((len(layout), 1))], 1)
    P = (np.linalg.inv(T_board_cam) @ X.T).T[:, :3]
    front = P[:, 2] > 1e-3
    uv = P[:, :2] / np.where(front, P[:, 2], 1.0)[:, None] * [K_img[0, 0], K_img[1, 1]] + K_img[:2, 2]
    if len(C) == 0 or not front.any():
        return np.zeros(0, int), np.zeros((0, 2))
    sep = np.linalg.norm(uv[front, None] - uv[None, front], axis=2)
    sep = sep[sep > 0].min() if front.sum() > 1 else 3 * max_gate_px
    gate = min(max_gate_px, sep / 3)
    dist = np.linalg.norm(uv[:, None] - C[None], axis=2)
    dist[~front] = np.inf
    if areas_px is not None:
        # A small disc of radius r at P, tilted by theta from its ray, covers the solid angle
        # pi r^2 cos(theta) / |P|^2, which is f^2 |P|^3 / z^3 times that in pixels.
        n_cam = np.linalg.inv(T_board_cam)[:3, 2]
        dist_m = np.maximum(np.linalg.norm(P, axis=1), 1e-9)
        cos_t = np.abs(P @ n_cam) / dist_m
        r_m = float(markers_meta["radius_m"])
        want = np.pi * K_img[0, 0] * K_img[1, 1] * r_m ** 2 * cos_t * dist_m / np.maximum(P[:, 2], 1e-3) ** 3
        ratio = np.asarray(areas_px, np.float64)[None, :] / np.maximum(want[:, None], 1e-9)
        dist[np.abs(ratio - 1.0) > area_tolerance] = np.inf
    labels, centres, free = [], [], np.ones(len(C), bool)
    for k in np.argsort(dist.min(1)):
        d = np.where(free, dist[k], np.inf)
        j = int(np.argmin(d))
        if d[j] <= gate:
            free[j] = False
            labels.append(int(k))
            centres.append(C[j])
    order = np.argsort(labels)
    return np.asarray(labels, int)[order], np.asarray(centres, np.float64).reshape(-1, 2)[order]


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
