"""A synthetic capture scene in the board frame, and ray queries against it.

The board is the supporting plane z = 0 (black, with four white circles at the marker
centres), the object rests on it, and the mirror ball (environment phase) too. Visibility
is open3d's RaycastingScene. Rays are cast with directions of camera-space z = 1, so the
hit distance ``t`` is directly the depth along the optical axis.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .materials import Material
from .meshes import sphere, vertex_normals
from .reflectance import normalize

NONE, BOARD, OBJECT, BALL = 0, 1, 2, 3


@dataclass
class Board:
    """The marker board: a square of side ``size_m`` centred on the origin."""

    centers_m: np.ndarray                         # (4, 2) circle centres on z = 0
    radius_m: float = 0.02
    size_m: float = 0.6
    white_rgb: tuple = (0.80, 0.80, 0.78)         # linear albedo of the printed white
    black_rgb: tuple = (0.035, 0.035, 0.04)
    white_ir: float = 0.85
    black_ir: float = 0.20
    markers: bool = True                          # False: a plain white sheet

    def is_white(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) board points -> (N,) bool inside a white circle (everything if no markers)."""
        white = np.zeros(len(xy), bool) if self.markers else np.ones(len(xy), bool)
        if self.markers:
            x, y = xy[:, 0], xy[:, 1]
            for cx, cy in np.asarray(self.centers_m):
                white |= (x - cx) ** 2 + (y - cy) ** 2 <= self.radius_m ** 2
        return white

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        h = self.size_m / 2
        v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float64)
        return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


@dataclass
class ObjectModel:
    """The object: a triangle mesh in board coordinates with its material."""

    vertices: np.ndarray   # (V, 3)
    faces: np.ndarray      # (F, 3) int32
    material: Material
    normals: np.ndarray = field(init=False)

    def __post_init__(self):
        self.normals = vertex_normals(self.vertices, self.faces)


@dataclass
class Ball:
    """A perfect mirror sphere resting on the board."""

    center_m: np.ndarray   # (3,)
    radius_m: float = 0.05
    rho_d_ir: float = 0.03     # the faint diffuse IR return that lets the Kinect see it at all
    depth_quality: float = 0.3  # weak IR return -> noisier depth with dropouts (paper §4.3)


@dataclass
class Hits:
    """Ray hits, all (N, ...). ``normal`` is the shading normal, ``geo_normal`` the facet's."""

    kind: np.ndarray        # (N,) int8: NONE, BOARD, OBJECT, BALL
    t: np.ndarray           # (N,) hit distance in units of the ray direction (inf if none)
    point: np.ndarray       # (N, 3)
    normal: np.ndarray      # (N, 3)
    geo_normal: np.ndarray  # (N, 3)
    prim: np.ndarray        # (N,) triangle index within its geometry
    bary: np.ndarray        # (N, 2) open3d's (u, v): p = (1-u-v) v0 + u v1 + v v2


class Scene:
    """Board plus optional object and ball, with a RaycastingScene built once."""

    def __init__(self, board: Board, obj: ObjectModel | None = None, ball: Ball | None = None):
        import open3d as o3d
        import open3d.core as o3c

        self.board, self.object, self.ball = board, obj, ball
        self._rs = o3d.t.geometry.RaycastingScene()
        self._kind_of_geometry = {}

        def add(v, f, kind):
            gid = self._rs.add_triangles(o3c.Tensor(np.asarray(v, np.float32)), o3c.Tensor(np.asarray(f, np.uint32)))
            self._kind_of_geometry[gid] = kind

        add(*board.mesh(), BOARD)
        if obj is not None:
            add(obj.vertices, obj.faces, OBJECT)
        if ball is not None:
            add(*sphere(ball.radius_m, ball.center_m, resolution=128), BALL)
        self._kinds = np.zeros(max(self._kind_of_geometry) + 2, np.int8)
        for gid, kind in self._kind_of_geometry.items():
            self._kinds[gid] = kind

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> Hits:
        """Rays from ``origin`` (3,) along ``directions`` (N, 3) (not normalised)."""
        import open3d.core as o3c

        N = directions.shape[0]
        rays = np.empty((N, 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = directions
        r = self._rs.cast_rays(o3c.Tensor(rays))
        t = r["t_hit"].numpy()
        gid = r["geometry_ids"].numpy()
        hit = np.isfinite(t)
        kind = np.where(hit, self._kinds[np.minimum(gid, len(self._kinds) - 1)], NONE).astype(np.int8)
        point = (rays[:, :3] + np.where(hit, t, 0.0)[:, None] * rays[:, 3:]).astype(np.float64)
        geo_n = r["primitive_normals"].numpy()
        prim = r["primitive_ids"].numpy()
        bary = r["primitive_uvs"].numpy()
        normal = geo_n.astype(np.float64)
        m = kind == OBJECT
        if m.any():
            f = self.object.faces[prim[m]]
            u, v = bary[m, :1], bary[m, 1:]
            nv = self.object.normals
            normal[m] = normalize((1 - u - v) * nv[f[:, 0]] + u * nv[f[:, 1]] + v * nv[f[:, 2]])
        m = kind == BALL
        if m.any():
            normal[m] = normalize(point[m] - self.ball.center_m)
        return Hits(kind, np.where(hit, t, np.inf), point, normal, geo_n, prim, bary)

    def visible_from(self, points: np.ndarray, source: np.ndarray) -> np.ndarray:
        """(N,) bool: nothing blocks the segment from ``source`` (3,) to each point (N, 3)."""
        import open3d.core as o3c

        rays = np.empty((len(points), 6), np.float32)
        rays[:, :3] = source
        np.subtract(points, source, out=rays[:, 3:], casting="same_kind")
        # the direction is the whole segment, so t = 1 is the point itself
        occluded = self._rs.test_occlusions(o3c.Tensor(rays), tnear=0.0, tfar=0.998).numpy()
        return ~occluded.astype(bool)

    def object_attributes(self, hits: Hits, mask: np.ndarray) -> dict[str, np.ndarray]:
        """Material at the object hits selected by ``mask``: rho_d (M,3), rho_d_ir (M,),
        cluster (M,) (the nearest vertex's, so clusters never blend)."""
        mat = self.object.material
        f = self.object.faces[hits.prim[mask]]
        u, v = hits.bary[mask, 0], hits.bary[mask, 1]
        w = np.stack([1 - u - v, u, v], 1)
        rho_d = np.einsum("nk,nkc->nc", w, mat.rho_d[f])
        rho_d_ir = np.einsum("nk,nk->n", w, mat.rho_d_ir[f])
        cluster = mat.cluster[f[np.arange(len(f)), np.argmax(w, 1)]]
        return {"rho_d": rho_d, "rho_d_ir": rho_d_ir, "cluster": cluster}
