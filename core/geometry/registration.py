"""Register a frame's pixels to the sample points: which points a camera sees, and where.

The appearance stages hang every measurement on the sample points ``{p_i}`` of §4.1.
For one frame they need, per visible point, the pixel it lands on. A point counts as
seen when it lies in front of the camera, faces it, projects inside the image and is
not hidden. Hiding is judged against the frame's own measured depth map when there is
one (a real occluder such as the user's hand then hides points too), else against a
z-buffer of the points themselves.

The measured depth lives on the depth camera's grid, which differs from the image being
registered: the IR image has 488 rows and its own K, and the RGB camera sits at
``T_depth_rgb`` from the depth camera. So the depth test reprojects each point into the
depth grid with ``K_depth`` and ``T_cam_depth`` rather than reusing the image pixel.
"""
from __future__ import annotations

import numpy as np


def _project(x: np.ndarray, y: np.ndarray, z: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera coordinates (M,) each, z > 0 -> subpixel (u, v), (M,) each."""
    iz = 1.0 / z
    return (K[0, 0] * x + K[0, 1] * y) * iz + K[0, 2], K[1, 1] * y * iz + K[1, 2]


def nearest_pixel(u: np.ndarray) -> np.ndarray:
    """Subpixel coordinates (...) -> the nearest pixel's, int64 (...).

    Pixel centres sit at integer coordinates (K's origin is the top-left pixel's centre).
    """
    return np.floor(u + 0.5).astype(np.int64)


def _zbuffer_min(flat: np.ndarray, z: np.ndarray, shape: tuple[int, int], splat_px: int) -> np.ndarray:
    """Nearest point depth per pixel, widened by a ``splat_px`` min filter, (H, W) float32 (inf = empty).

    Sample points are sparse: a surface in front leaves holes between its points through
    which points behind it would show. The min filter closes holes up to ``splat_px``
    pixels wide, the point spacing in pixels.
    """
    import cv2

    h, w = shape
    zb = np.full(h * w, np.inf, np.float32)
    np.minimum.at(zb, flat, z.astype(np.float32))
    zb = zb.reshape(h, w)
    if splat_px > 1:
        zb = cv2.erode(zb, np.ones((splat_px, splat_px), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return zb


def project_visible(points_board: np.ndarray, normals_board: np.ndarray, T_board_cam: np.ndarray,
                    K: np.ndarray, shape: tuple[int, int], depth_m: np.ndarray | None = None,
                    K_depth: np.ndarray | None = None, T_cam_depth: np.ndarray | None = None,
                    depth_tol_m: float = 0.01, min_cos: float = 0.0,
                    splat_px: int = 3, subpixel: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Which sample points the camera sees, and at which pixel of its image.

    points_board, normals_board: (N, 3) in the board frame (normals unit).
    T_board_cam: (4, 4) maps camera coordinates to board coordinates.
    K: (3, 3) intrinsics of the image being registered; shape: its (H, W).
    depth_m: (Hd, Wd) float32 measured depth of the same instant (0 = no reading), on the
        depth camera's grid with intrinsics ``K_depth`` (default ``K``). ``T_cam_depth``
        (4, 4) maps depth-camera coordinates to this camera's (default identity: the
        image is the depth camera's own, as for depth and IR).
    depth_tol_m: a point is hidden when its depth differs from the occluding surface's
        (the measured depth at its depth pixel, or the z-buffer) by more than this;
        points with no depth reading are not seen.
    min_cos: points whose normal makes cos <= min_cos with the direction to the camera
        are rejected as back-facing (or too grazing).
    splat_px: z-buffer hole-closing window in pixels (only without ``depth_m``).
    subpixel: return where each point projects, not the pixel it lands on.

    Returns idx (M,) int64 ascending indices of the seen points and pix (M, 2) int32
    their pixel (col, row) in the image, or with ``subpixel`` (M, 2) float32 their
    projection (col, row), whose :func:`nearest_pixel` is that pixel.
    """
    P = np.asarray(points_board, np.float32)
    Nrm = np.asarray(normals_board, np.float32)
    if P.ndim != 2 or P.shape[1] != 3 or Nrm.shape != P.shape:
        raise ValueError(f"project_visible: points_board {P.shape} and normals_board {Nrm.shape} "
                         "must both be (N, 3)")
    T = np.asarray(T_board_cam, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"project_visible: T_board_cam must be (4, 4), got {T.shape}")
    K = np.asarray(K, np.float64)
    h, w = int(shape[0]), int(shape[1])
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    # Board -> camera: p_cam = R^T (p - t), kept as rows (x, y, z) of (3, N) so that every
    # later step works on contiguous vectors. The operands are made C-contiguous: numpy
    # hands a transposed view to its slow generic loop instead of BLAS (10x here). t is
    # subtracted from the rows: broadcast over an axis of length 3, as in P - t, it costs
    # 4x the rest of the transform.
    pc = R.T @ (np.ascontiguousarray(P.T) - t[:, None])
    nc = R.T @ np.ascontiguousarray(Nrm.T)
    # Facing test: cos of the normal with the unit direction from the point to the camera,
    # -n.p / |p| > min_cos, written without a division.
    ndotp = -(nc[0] * pc[0] + nc[1] * pc[1] + nc[2] * pc[2])
    facing = ndotp > 0 if min_cos == 0 else ndotp > min_cos * np.sqrt((pc * pc).sum(0))
    keep = np.flatnonzero((pc[2] > 1e-6) & facing)
    pk = pc.take(keep, axis=1)
    u, v = _project(pk[0], pk[1], pk[2], K)
    col, row = nearest_pixel(u), nearest_pixel(v)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    sel = np.flatnonzero(inside)
    keep, col, row, pk = keep[sel], col[sel], row[sel], pk.take(sel, axis=1)
    if subpixel:
        u, v = u[sel], v[sel]
    zk = pk[2]

    if depth_m is not None:
        D = np.asarray(depth_m, np.float32)
        Kd = K if K_depth is None else np.asarray(K_depth, np.float64)
        if T_cam_depth is not None:
            Tcd = np.asarray(T_cam_depth, np.float32)
            # Camera -> depth camera: the inverse of T_cam_depth.
            pk = Tcd[:3, :3].T @ (pk - Tcd[:3, 3:4])
        zd = pk[2]
        ok = zd > 1e-6
        cd, rd = (nearest_pixel(c) for c in _project(pk[0], pk[1], np.where(ok, zd, 1.0), Kd))
        hd, wd = D.shape
        ok &= (cd >= 0) & (cd < wd) & (rd >= 0) & (rd < hd)
        meas = np.zeros(len(keep), np.float32)
        meas[ok] = D[rd[ok], cd[ok]]
        ok &= (meas > 0) & (np.abs(zd - meas) <= depth_tol_m)
    else:
        flat = row * w + col
        zb = _zbuffer_min(flat, zk, (h, w), int(splat_px))
        ok = zk <= zb.reshape(-1)[flat] + depth_tol_m

    pix = np.stack([u[ok], v[ok]], 1) if subpixel else np.stack([col[ok], row[ok]], 1).astype(np.int32)
    return keep[ok].astype(np.int64), pix
