"""A triangle mesh over the sample points by ball pivoting (paper §6), cleaned.

Ball pivoting keeps the sample points as the mesh vertices, so every vertex of the
result still knows which sample point it is (``point_index``) and the per-point values
(ρd, cluster, coverage) carry over without resampling.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Ball radii as multiples of the mean nearest-neighbour spacing. Random surface samples
# leave gaps of two to three spacings; the largest ball bridges those without spanning
# real concavities. Measured on 100k points of a sphere: [1, 2, 4] leaves ~350 small
# holes, and is 3x faster than [1.5, 3] or [2, 4], which leave more.
RADII_IN_SPACINGS = (1.0, 2.0, 4.0)


@dataclass
class PivotMesh:
    """vertices (V, 3) float32, faces (F, 3) int32, point_index (V,) int64: source point per vertex."""

    vertices: np.ndarray
    faces: np.ndarray
    point_index: np.ndarray
    spacing_m: float
    n_holes_filled: int
    n_faces_removed: int
    n_faces_flipped: int


def point_spacing(points: np.ndarray) -> float:
    """Mean distance from each point to its nearest neighbour, metres."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    d = np.asarray(pc.compute_nearest_neighbor_distance())
    d = d[np.isfinite(d) & (d > 0)]
    if d.size == 0:
        raise ValueError("points: all sample points coincide; cannot choose ball-pivoting radii")
    return float(d.mean())


def ball_pivot(points: np.ndarray, normals: np.ndarray, spacing_m: float | None = None,
               min_component_fraction: float = 0.01) -> PivotMesh:
    """Ball-pivoting mesh of ``points (N, 3)`` with unit ``normals (N, 3)``, then cleaned.

    Cleaning: duplicated, degenerate and non-manifold-edge faces are dropped, faces around
    non-manifold vertices are cut out, holes are closed, and components smaller than
    ``min_component_fraction`` of all faces (stray sheets from noise) are removed.
    """
    import open3d as o3d

    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise ValueError(f"points: expected (N >= 4, 3), got shape {points.shape}")
    if normals.shape != points.shape:
        raise ValueError(f"normals: shape {normals.shape} does not match points {points.shape}")
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise ValueError("points/normals: contain NaN or inf")
    spacing = point_spacing(points) if spacing_m is None else float(spacing_m)

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.normals = o3d.utility.Vector3dVector(normals)
    radii = o3d.utility.DoubleVector([r * spacing for r in RADII_IN_SPACINGS])
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pc, radii)
    n_pivoted = len(mesh.triangles)
    faces, n_filled = _clean(mesh, min_component_fraction)
    if len(faces) == 0:
        raise ValueError(f"ball pivoting made no faces from {len(points)} points "
                         f"(spacing {spacing:.4g} m); are the points a surface sample?")
    faces, n_flipped = orient_faces(points, normals, faces)
    used = np.unique(faces)
    remap = np.full(len(points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return PivotMesh(points[used].astype(np.float32), remap[faces].astype(np.int32), used,
                     spacing, n_filled, max(0, n_pivoted + n_filled - len(faces)), n_flipped)


def orient_faces(points: np.ndarray, normals: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """``faces (F, 3)`` into ``points (N, 3)``, each wound so that its normal agrees with the
    sum of its corners' unit ``normals (N, 3)``; returns the faces and how many were turned.

    Ball pivoting and the hole filling leave 1-2 % of the faces wound against the points'
    normals (1.3 % on the three-materials scan, 2.3 % on Spot's). Cycles takes the side a ray
    hits from the face's winding, so there a vertex's own normal shades the back side: dark
    specks once the mesh carries the points' normals.
    """
    P = np.asarray(points, np.float64)
    F = np.asarray(faces, np.int64)
    fn = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    back = np.einsum("ij,ij->i", fn, np.asarray(normals, np.float64)[F].sum(1)) < 0
    F = F.copy()
    F[back] = F[back][:, [0, 2, 1]]
    return F, int(back.sum())


def _clean(mesh, min_component_fraction: float) -> tuple[np.ndarray, int]:
    """Faces (F, 3) of the cleaned mesh, indices into the original vertices; and faces added."""
    import open3d as o3d

    n_added = 0
    for _ in range(3):
        mesh.remove_duplicated_triangles()
        mesh.remove_degenerate_triangles()
        mesh.remove_non_manifold_edges()
        _cut_non_manifold_vertices(mesh)
        faces = np.asarray(mesh.triangles, np.int64)
        if boundary_edge_count(faces):
            # fill_holes only adds faces between existing boundary vertices, so indices
            # hold. open3d 0.20 returns garbage indices for a mesh with no hole, hence the
            # guard above and the range check here.
            filled = o3d.t.geometry.TriangleMesh.from_legacy(mesh).fill_holes(hole_size=1e30)
            new = np.array(filled.to_legacy().triangles, np.int64)
            if len(new) >= len(faces) and new.min() >= 0 and new.max() < len(mesh.vertices):
                n_added += len(new) - len(faces)
                # A fresh mesh: assigning triangles in place leaves stale per-face caches.
                mesh = o3d.geometry.TriangleMesh(mesh.vertices, o3d.utility.Vector3iVector(new))
        if mesh.is_edge_manifold() and not len(mesh.get_non_manifold_vertices()):
            break
    mesh.remove_duplicated_triangles()
    mesh.remove_degenerate_triangles()
    mesh.remove_non_manifold_edges()
    _cut_non_manifold_vertices(mesh)
    labels, counts, _ = mesh.cluster_connected_triangles()
    labels, counts = np.asarray(labels), np.asarray(counts)
    keep = counts[labels] >= max(1, min_component_fraction * len(labels))
    return np.asarray(mesh.triangles, np.int64)[keep], n_added


def _cut_non_manifold_vertices(mesh) -> None:
    """Drop the faces around vertices whose fan is not a single disc; fill_holes closes them."""
    bad = np.asarray(mesh.get_non_manifold_vertices())
    if bad.size:
        faces = np.asarray(mesh.triangles)
        mask = np.isin(faces, bad).any(axis=1)
        mesh.remove_triangles_by_mask(mask)


def boundary_edge_count(faces: np.ndarray) -> int:
    """Edges used by exactly one face: 0 for a closed (watertight) surface."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return 0
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    # One int64 key per undirected edge: np.unique on rows (axis=0) is 5x slower.
    key = np.minimum(e[:, 0], e[:, 1]) * (int(f.max()) + 1) + np.maximum(e[:, 0], e[:, 1])
    _, counts = np.unique(key, return_counts=True)
    return int((counts == 1).sum())
