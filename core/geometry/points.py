"""The sample points of §4.1: area-uniform samples of the object mesh, smoothed normals,
and a spatial grid for nearest-point queries.

Normals come from the fused surface: area-weighted vertex normals, bilateral-filtered
over neighbouring vertices (each normal becomes the average of its neighbours' weighted
by distance and by how much they agree with it, so noise is smoothed while creases
survive: the normal-domain form of [FDCO03]), then interpolated at the samples.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SMOOTH_RADIUS_M = 0.006   # spot's ears and legs lose detail at 8 mm; the smooth objects gain up to 12
SMOOTH_ITERATIONS = 2


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n points on a mesh with probability proportional to area.

    vertices (V, 3), faces (F, 3). Returns points (n, 3) float64, face index (n,) int64,
    barycentric weights (n, 3).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if len(F) == 0:
        raise ValueError("sample_surface: the mesh has no faces (nothing was fused inside the box?)")
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    cdf = np.cumsum(area)
    if cdf[-1] <= 0:
        raise ValueError("sample_surface: the mesh has zero area")
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(F) - 1)
    # Uniform barycentrics: the square-root trick folds a unit square onto the triangle.
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    P = bary[:, :1] * a[face] + bary[:, 1:2] * b[face] + bary[:, 2:] * c[face]
    return P, face, bary


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) (0 for unused vertices)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # length = 2 * area
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(ln > 0, ln, 1)


@dataclass
class SpatialGrid:
    """Points hashed into cubic cells of side ``cell_m`` for neighbour queries.

    A query looks in the 2x2x2 cells nearest to it, so every point within cell_m / 2 is
    found. table (C, K) holds the point indices of each occupied cell (-1 padding).
    """

    points: np.ndarray
    cell_m: float
    keys: np.ndarray       # (C,) sorted cell keys
    table: np.ndarray      # (C, K) int64

    @classmethod
    def build(cls, points: np.ndarray, cell_m: float) -> "SpatialGrid":
        P = np.asarray(points, np.float64)
        key = cls._key(np.floor(P / cell_m).astype(np.int64))
        order = np.argsort(key, kind="stable")
        ks = key[order]
        uniq, start, count = np.unique(ks, return_index=True, return_counts=True)
        kmax = int(count.max()) if len(count) else 1
        table = np.full((len(uniq), kmax), -1, np.int64)
        slot = np.arange(len(ks)) - np.repeat(start, count)
        table[np.repeat(np.arange(len(uniq)), count), slot] = order
        return cls(P, float(cell_m), uniq, table)

    @staticmethod
    def _key(ijk: np.ndarray) -> np.ndarray:
        # 21 bits per axis, offset so negative cells stay positive.
        o = ijk + (1 << 20)
        return (o[..., 0] << 42) | (o[..., 1] << 21) | o[..., 2]

    def candidates(self, q: np.ndarray) -> np.ndarray:
        """Indices (M, 8K) of the points in the 2x2x2 cells around each query (M, 3); -1 padded."""
        q = np.asarray(q, np.float64)
        f = q / self.cell_m
        base = np.floor(f - 0.5).astype(np.int64)
        out = []
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    k = self._key(base + [dx, dy, dz])
                    row = np.searchsorted(self.keys, k)
                    row = np.minimum(row, len(self.keys) - 1)
                    hit = self.keys[row] == k
                    out.append(np.where(hit[:, None], self.table[row], -1))
        return np.concatenate(out, 1)

    def nearest(self, q: np.ndarray, max_dist_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point to each query (M, 3) -> (index (M,) int64, -1 if none within
        ``max_dist_m`` (default cell_m / 2), distance (M,))."""
        q = np.asarray(q, np.float64)
        lim = self.cell_m / 2 if max_dist_m is None else max_dist_m
        idx = np.full(len(q), -1, np.int64)
        dist = np.full(len(q), np.inf)
        for s in range(0, len(q), 65536):
            qs = q[s:s + 65536]
            c = self.candidates(qs)
            d2 = ((self.points[np.maximum(c, 0)] - qs[:, None]) ** 2).sum(-1)
            d2[c < 0] = np.inf
            j = d2.argmin(1)
            best = d2[np.arange(len(qs)), j]
            ok = best <= lim * lim
            idx[s:s + len(qs)][ok] = c[np.arange(len(qs)), j][ok]
            dist[s:s + len(qs)][ok] = np.sqrt(best[ok])
        return idx, dist


def bilateral_normals(points: np.ndarray, normals: np.ndarray, radius_m: float,
                      sigma_angle_deg: float = 20.0, iterations: int = 1) -> np.ndarray:
    """Bilateral filtering of point normals (N, 3) over neighbours within ``radius_m``.

    Weights: Gaussian in distance (sigma = radius / 2) times Gaussian in the angle
    between the normals (sigma_angle_deg), so a crease's two sides do not mix.
    """
    P = np.asarray(points, np.float64)
    Nrm = np.asarray(normals, np.float64)
    grid = SpatialGrid.build(P, 2 * radius_m)
    ss = radius_m / 2
    sr = 1 - np.cos(np.radians(sigma_angle_deg))
    for _ in range(iterations):
        out = np.empty_like(Nrm)
        for s in range(0, len(P), 8192):
            c = grid.candidates(P[s:s + 8192])
            cc = np.maximum(c, 0)
            d2 = ((P[cc] - P[s:s + 8192, None]) ** 2).sum(-1)
            nd = 1 - (Nrm[cc] * Nrm[s:s + 8192, None]).sum(-1)
            w = np.exp(-d2 / (2 * ss * ss)) * np.exp(-(nd / sr) ** 2 / 2)
            w[(c < 0) | (d2 > radius_m * radius_m)] = 0
            acc = (w[..., None] * Nrm[cc]).sum(1)
            ln = np.linalg.norm(acc, axis=1, keepdims=True)
            out[s:s + 8192] = np.where(ln > 0, acc / np.where(ln > 0, ln, 1), Nrm[s:s + 8192])
        Nrm = out
    return Nrm


def sample_points(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0,
                  smooth_radius_m: float = SMOOTH_RADIUS_M, smooth_iterations: int = SMOOTH_ITERATIONS
                  ) -> tuple[np.ndarray, np.ndarray]:
    """§4.1's points: n area-uniform samples (n, 3) float32 and unit normals (n, 3) float32,
    interpolated from the mesh's bilateral-smoothed vertex normals.

    The filter runs over the vertices (a few thousand for an object at 3 mm voxels) rather
    than the samples: the same smoothing at 4 mm cost 0.3 s instead of 48 s, which affords
    the wider, repeated pass that the TSDF's noise wants (normal error against the true
    surface on the three-materials session: 2.84 deg RMS raw, 1.76 at 4 mm x 1, 1.21 at
    8 mm x 2; a Ward lobe of alpha 0.05 read 0.061 through the 1.76 deg normals).
    """
    rng = np.random.default_rng(seed)
    P, face, bary = sample_surface(vertices, faces, n, rng)
    vn = bilateral_normals(vertices, vertex_normals(vertices, faces), smooth_radius_m,
                           iterations=smooth_iterations)
    F = np.asarray(faces, np.int64)[face]
    Nrm = (bary[:, :, None] * vn[F]).sum(1)
    ln = np.linalg.norm(Nrm, axis=1, keepdims=True)
    Nrm = Nrm / np.where(ln > 0, ln, 1)
    return P.astype(np.float32), Nrm.astype(np.float32)
