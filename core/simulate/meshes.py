"""Object meshes for synthetic scenes: OBJ loading, a procedural sphere, and placing a
mesh on the board (z up, resting on z = 0, centred on the board origin)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def load_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices (V, 3) float64, triangles (F, 3) int32 (polygons fanned) and per-vertex
    texture coordinates (V, 2) (the first ``vt`` a vertex is used with) or None."""
    path = Path(path)
    verts, uvs, faces, face_uv = [], [], [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vt":
                uvs.append([float(x) for x in parts[1:3]])
            elif parts[0] == "f":
                idx = [p.split("/") for p in parts[1:]]
                vi = [int(p[0]) for p in idx]
                ti = [int(p[1]) if len(p) > 1 and p[1] else 0 for p in idx]
                for k in range(1, len(vi) - 1):
                    faces.append([vi[0], vi[k], vi[k + 1]])
                    face_uv.append([ti[0], ti[k], ti[k + 1]])
        except (ValueError, IndexError) as e:
            raise ValueError(f"{path} line {n}: malformed OBJ statement {line!r} ({e})") from e
    V = np.asarray(verts, np.float64)
    F = np.asarray(faces, np.int64)
    F = np.where(F < 0, F + len(V), F - 1)  # OBJ is 1-based; negatives count from the end
    if V.size == 0 or F.size == 0 or F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"{path}: no triangles or face indices out of range")
    uv = None
    FT = np.asarray(face_uv, np.int64)
    if uvs and (FT > 0).all():
        uv = np.zeros((len(V), 2))
        uv[F.reshape(-1)[::-1]] = np.asarray(uvs)[FT.reshape(-1)[::-1] - 1]  # first use wins
    return V, F.astype(np.int32), uv


def place_on_board(vertices: np.ndarray, size_m: float, y_up: bool = True) -> np.ndarray:
    """Turn a y-up mesh z-up, scale its largest extent to ``size_m`` and rest it on the
    board: centred on x = y = 0, lowest point at z = 0. (V, 3) -> (V, 3)."""
    if not 0.08 <= size_m <= 0.30:
        raise ValueError(f"object size {size_m} m is outside the 8-30 cm the capture box allows")
    v = np.asarray(vertices, np.float64)
    if y_up:
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], -1)
    lo, hi = v.min(0), v.max(0)
    v = (v - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) * (size_m / (hi - lo).max())
    return v


def sphere(radius: float, center, resolution: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere: vertices (V, 3), faces (F, 3) int32, outward winding."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=float(radius), resolution=resolution)
    return np.asarray(m.vertices) + np.asarray(center, np.float64), np.asarray(m.triangles, np.int32)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3)."""
    v = vertices[faces]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def subdivide_midpoint(vertices: np.ndarray, faces: np.ndarray, attrs: dict[str, np.ndarray] | None = None):
    """Split every triangle in four at its edge midpoints (same surface, 4x the faces).

    attrs: per-vertex arrays, averaged onto the new vertices. Returns (V', F', attrs').
    """
    attrs = attrs or {}
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(edges, 1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mid = len(vertices) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    V = np.concatenate([vertices, vertices[uniq].mean(1)])
    out_attrs = {k: np.concatenate([a, a[uniq].mean(1).astype(a.dtype)]) for k, a in attrs.items()}
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
    F = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                        np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)]).astype(np.int32)
    return V, F, out_attrs
