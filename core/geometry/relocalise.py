"""Put a frame back into the model when frame-to-frame tracking cannot.

Two cases need it: tracking was lost, and a new capture phase starts somewhere else on
the orbit (the phases are separate sweeps; the geometry phase has depth only, so the
board frame comes from the IR or RGB circles of a later phase). The frame's board pose
is known from its circles; what is missing is where the board sits in the model. The
board plane is found in the model (RANSAC), which fixes three degrees of freedom; the
turn about the plane normal is searched in steps, the in-plane offset starts from the
centroids of what stands on the board, and point-to-plane ICP (open3d, KD-tree
correspondences) settles each start. The best-fitting start wins.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Relocalisation:
    T_model_board: np.ndarray   # (4, 4)
    fitness: float              # fraction of frame points with a model point within 1 cm
    rmse_m: float


def fit_plane_ransac(points: np.ndarray, tol_m: float = 0.004, iterations: int = 300,
                     seed: int = 0) -> tuple[np.ndarray, float, np.ndarray]:
    """Dominant plane of points (N, 3): unit normal n, offset c (n . p = c), inlier mask (N,)."""
    P = np.asarray(points, np.float64)
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(iterations):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        ln = np.linalg.norm(n)
        if ln < 1e-9:
            continue
        n /= ln
        k = int((np.abs((P - a) @ n) < tol_m).sum())
        if k > best_n:
            best, best_n = (n, float(n @ a)), k
    n, c = best
    inl = np.abs(P @ n - c) < tol_m
    m = P[inl].mean(0)
    _, _, Vt = np.linalg.svd(P[inl] - m, full_matrices=False)
    n = Vt[2]
    c = float(n @ m)
    return n, c, np.abs(P @ n - c) < tol_m


def _frame_on_plane(n: np.ndarray, c: float) -> np.ndarray:
    """A frame (4, 4) with z along n, origin on the plane n . p = c nearest the origin."""
    z = n / np.linalg.norm(n)
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = z * c
    return T


def relocalise_board(frame_points_board: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray,
                     up_hint: np.ndarray, yaw_steps: int = 24, above_m: float = 0.01) -> Relocalisation:
    """Where the board frame sits in the model.

    frame_points_board: (N, 3) a depth frame's points in board coordinates (from its circles).
    model_points, model_normals: (M, 3) the fused surface in model coordinates.
    up_hint: (3,) a direction in model coordinates on the cameras' side of the board
    (e.g. the mean camera position minus the model centroid) to orient the plane normal.
    """
    import open3d as o3d

    M = np.asarray(model_points, np.float64)
    n, c, on_plane = fit_plane_ransac(M)
    if n @ np.asarray(up_hint, np.float64) < 0:
        n, c = -n, -c
    T_model_plane = _frame_on_plane(n, c)
    # What stands on the board, in the plane's frame and in the board frame.
    Mp = (M - T_model_plane[:3, 3]) @ T_model_plane[:3, :3]
    obj_m = Mp[Mp[:, 2] > above_m]
    F = np.asarray(frame_points_board, np.float64)
    obj_f = F[F[:, 2] > above_m]
    if len(obj_m) < 50 or len(obj_f) < 50:
        # Nothing but the board: every turn fits equally; keep the plane frame itself.
        return Relocalisation(T_model_plane, 0.0, np.inf)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(F))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(M))
    tgt.normals = o3d.utility.Vector3dVector(np.asarray(model_normals, np.float64))
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=30)
    best = None
    for k in range(yaw_steps):
        a = 2 * np.pi * k / yaw_steps
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        # plane <- board: turn by a, then shift so the object centroids meet in the plane.
        shift = obj_m[:, :2].mean(0) - (obj_f[:, :2] @ Rz[:2, :2].T).mean(0)
        T_plane_board = np.eye(4)
        T_plane_board[:3, :3] = Rz
        T_plane_board[:2, 3] = shift
        T0 = T_model_plane @ T_plane_board
        r = reg.registration_icp(src, tgt, 0.02, T0, reg.TransformationEstimationPointToPlane(), crit)
        r = reg.registration_icp(src, tgt, 0.006, r.transformation, reg.TransformationEstimationPointToPlane(), crit)
        ev = reg.evaluate_registration(src, tgt, 0.01, r.transformation)
        if best is None or ev.fitness > best.fitness + 1e-3 or (
                abs(ev.fitness - best.fitness) <= 1e-3 and ev.inlier_rmse < best.rmse_m):
            best = Relocalisation(np.asarray(r.transformation).copy(), float(ev.fitness), float(ev.inlier_rmse))
    return best


