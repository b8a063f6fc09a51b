"""The geometry stage (§4.1): KinectFusion over the object phases, in the board frame.

Every depth frame of the geometry, reflectance and albedo phases is tracked
(``tracking.py``); only the geometry phase is integrated. The fused surface is cut to
the capture box and sampled into the points of §4.1.

Options (``ctx.settings.options["geometry"]``): any FusionParams field (voxel_m,
depth_max_m, track_scale, iterations, outlier_m, ...; centred_tsdf, edge_jump_m and
trunc_voxels default to ``OBJECT_FUSION``'s: the exact TSDF without depth edges, in a
2.5-voxel band), box_z_min_m (board clearance, default 4 mm), smooth_radius_m and
smooth_iterations (the vertex-normal filter, 6 mm x 2).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generator

import numpy as np

from ..session import Progress, StageContext
from .fusion import OBJECT_FUSION, fusion_params
from .markers import box_mask, box_overflow, crop_mesh
from .points import SMOOTH_ITERATIONS, SMOOTH_RADIUS_M, sample_points
from .tracking import track_sequence

OBJECT_PHASES = ("geometry", "reflectance", "albedo")


@dataclass
class GeometryResult:
    points_board: np.ndarray
    normals_board: np.ndarray
    mesh_vertices_board: np.ndarray
    mesh_faces: np.ndarray
    frame_ids: np.ndarray
    frame_times: np.ndarray
    T_board_depth: np.ndarray
    board_found: bool
    lost_frame_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def run_geometry(ctx: StageContext) -> Generator[Progress, None, GeometryResult | None]:
    src, meta = ctx.source, ctx.source.meta
    phases = [p["name"] for p in meta.get("phases", [])]
    if "geometry" not in phases:
        ctx.warn("the recording has no geometry phase: nothing to fuse")
        yield Progress("geometry", 1.0, "no geometry phase in this recording", warnings=list(ctx.warnings))
        return None
    opt = lambda k, d: ctx.settings.option("geometry", k, d)  # noqa: E731
    params = fusion_params({**OBJECT_FUSION, **ctx.settings.options.get("geometry", {})}, "markers" in meta)
    log = yield from track_sequence(src, "geometry", OBJECT_PHASES, ("geometry",), params)
    for w in log.warnings:
        ctx.warn(w)
    kf, T_board_W = log.kf, log.T_board_W
    board_found = T_board_W is not None
    if not board_found:
        ctx.warn("no markers found: the four white circles were not seen in any IR or RGB frame; "
                 "geometry is kept in the first depth camera's frame (no capture box, no board alignment)")
        T_board_W = np.eye(4)
    if kf.n_integrated == 0:
        ctx.warn("no geometry frame could be tracked: nothing was fused")
        yield Progress("geometry", 1.0, "nothing fused", warnings=list(ctx.warnings))
        return None
    V, F = canonical_mesh(*kf.extract_mesh())
    V = V @ T_board_W[:3, :3].T.astype(np.float32) + T_board_W[:3, 3].astype(np.float32)
    if board_found:
        box = meta["markers"]["box_m"]
        zmin = float(opt("box_z_min_m", 0.004))
        over = box_overflow(V, box, zmin)
        if over > 0.05:
            ctx.warn(f"the object is outside the box: {over:.0%} of the surface standing on the board lies just "
                     "outside markers.box_m; centre the object between the circles or enlarge the box")
        V, F = crop_mesh(V, F, box_mask(V, box, zmin))
        if len(F) == 0:
            ctx.warn("the object is outside the box: nothing was fused inside markers.box_m")
            yield Progress("geometry", 1.0, "nothing inside the capture box", warnings=list(ctx.warnings))
            return None
    yield Progress("geometry", 0.995, f"sampling {ctx.settings.n_points} points")
    P, N = sample_points(V, F, int(ctx.settings.n_points), ctx.settings.seed,
                         float(opt("smooth_radius_m", SMOOTH_RADIUS_M)), int(opt("smooth_iterations", SMOOTH_ITERATIONS)))
    T = np.array([T_board_W @ p for p in log.poses]) if log.poses else np.zeros((0, 4, 4))
    result = GeometryResult(P, N, V.astype(np.float32), F.astype(np.int32), np.asarray(log.ids, np.int64),
                            np.asarray(log.times, np.float64), T, bool(board_found),
                            np.asarray(log.lost, np.int64))
    yield Progress("geometry", 1.0, f"fused {kf.n_integrated} frames, {len(V)} vertices, {len(P)} points",
                   preview={"points": P}, warnings=list(ctx.warnings))
    return result


def canonical_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh (V, 3), (F, 3) with vertices sorted by position and faces by their vertex ids
    (each face rotated to start at its lowest id, winding kept). open3d's marching cubes
    returns the same surface in a different order run to run (its voxel hash map), and the
    points are sampled by face index: without this, two identical runs sample different points."""
    V = np.asarray(vertices)
    F = np.asarray(faces)
    if len(V) == 0:
        return V, F
    order = np.lexsort(V.T[::-1])
    new_id = np.empty(len(V), F.dtype)
    new_id[order] = np.arange(len(V), dtype=F.dtype)
    F = new_id[F]
    F = np.take_along_axis(F, (np.argmin(F, 1)[:, None] + np.arange(3)) % 3, 1)
    return V[order], F[np.lexsort(F.T[::-1])]
