"""A small ray-cast scene for the geometry and lighting tests, and checks of it.

The virtual Kinect (core/simulate) is the full physical simulator; this is a lighter
stand-in the geometry tests can build in a second: the marker board (black with four
white circles), an object from ../shared/data/meshes or a sphere, and cameras on an
orbit, rendered with open3d's RaycastingScene. Depth is z-depth with optional Gaussian
noise growing with z^2 like the Kinect's; IR and RGB are plain albedo * cos shading.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

CENTERS_M = [[0.15, 0.15], [-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]]
RADIUS_M = 0.02
BOX_M = [0.25, 0.25, 0.35]
K_DEPTH = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])
K_IR = np.array([[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]])
K_RGB = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
T_DEPTH_RGB = np.array([[1, 0, 0, 0.025], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def meta(ball_radius_m: float | None = None) -> dict:
    """recording.json-like metadata for this scene."""
    phases = [{"name": "geometry"}, {"name": "reflectance"}, {"name": "albedo"}]
    if ball_radius_m is not None:
        phases.insert(0, {"name": "environment", "target": "mirror-ball", "ball_radius_m": ball_radius_m})
    return {
        "depth": {"width": 640, "height": 480, "encoding": "depth-mm", "K": K_DEPTH.tolist()},
        "ir": {"width": 640, "height": 488, "bits": 10, "K": K_IR.tolist()},
        "rgb": {"width": 640, "height": 480, "encoding": "rgb", "transfer": "linear",
                "K": K_RGB.tolist(), "T_depth_rgb": T_DEPTH_RGB.tolist()},
        "markers": {"centers_m": CENTERS_M, "radius_m": RADIUS_M, "box_m": BOX_M},
        "phases": phases,
    }


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_board_cam (4, 4) of an OpenCV camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def orbit(n: int, radius_m: float = 0.6, elev_deg: float = 40.0, target=(0.0, 0.0, 0.05),
          turns: float = 1.0, wobble_m: float = 0.0, seed: int = 0, start_deg: float = -90.0) -> np.ndarray:
    """n camera poses T_board_cam (n, 4, 4) on a circle around ``target``, hand-held wobble optional.

    The first camera stands on the board's -y side (azimuth ``start_deg``), where the
    marker labelling convention expects a scan to start."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        a = np.radians(start_deg) + 2 * np.pi * turns * k / n
        e = np.radians(elev_deg)
        eye = np.array(target) + radius_m * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        eye = eye + rng.normal(0, wobble_m, 3) if wobble_m else eye
        out.append(look_at(eye, np.array(target)))
    return np.array(out)


def bunny_vertices_faces(meshes_dir, height_m: float = 0.12) -> tuple[np.ndarray, np.ndarray]:
    """The Stanford bunny standing on the board at the origin, (V, 3), (F, 3)."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(meshes_dir / "stanford-bunny.obj"))
    v = np.asarray(m.vertices)[:, [0, 2, 1]] * [1, -1, 1]   # y up -> z up, right-handed
    v = v - [(v[:, 0].min() + v[:, 0].max()) / 2, (v[:, 1].min() + v[:, 1].max()) / 2, v[:, 2].min()]
    v *= height_m / v[:, 2].max()
    f = np.asarray(m.triangles)[:, [0, 2, 1]]
    return v.astype(np.float64), f.astype(np.int64)


def sphere_vertices_faces(center, radius_m: float, res: int = 60) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius_m, res)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.triangles)


@dataclass
class Scene:
    """Board of half-size ``board_half_m`` plus meshes; albedo per mesh (board: circles)."""

    meshes: list = field(default_factory=list)          # [(V, F, albedo_rgb)]
    board_half_m: float = 0.35
    board_black: float = 0.04
    _rc: object = None

    def build(self) -> "Scene":
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        h = self.board_half_m
        bv = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
        bf = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
        rc.add_triangles(bv, bf)
        for v, f, _ in self.meshes:
            rc.add_triangles(np.asarray(v, np.float32), np.asarray(f, np.uint32))
        self._rc = rc
        return self

    def cast(self, T_board_cam: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> dict:
        """z-depth (H, W), unit normals (H, W, 3) board frame, hit points (H, W, 3), geometry id (H, W)."""
        import open3d.core as o3c

        h, w = shape
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
        R, t = T_board_cam[:3, :3], T_board_cam[:3, 3]
        d = rays_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, d.shape), d], -1).astype(np.float32)
        ans = self._rc.cast_rays(o3c.Tensor(rays))
        thit = ans["t_hit"].numpy()
        hit = np.isfinite(thit)
        gid = np.where(hit, ans["geometry_ids"].numpy().astype(np.int64), -1)
        z = np.where(hit, thit, 0.0).astype(np.float32)   # ray z-component is 1: t is z-depth
        n = ans["primitive_normals"].numpy().astype(np.float64)
        # Face normals toward the camera (the board's two triangles are both +z already).
        flip = (n * d).sum(-1) > 0
        n[flip] *= -1
        p = t + d * np.where(hit, thit, 0.0)[..., None]
        return {"depth": z, "normal": n, "points": p, "gid": gid, "dir": d / np.linalg.norm(d, axis=-1, keepdims=True)}

    def albedo(self, hit: dict) -> np.ndarray:
        """Per-pixel RGB albedo (H, W, 3)."""
        p, gid = hit["points"], hit["gid"]
        a = np.zeros(p.shape, np.float64)
        on_board = gid == 0
        a[on_board] = self.board_black
        for c in CENTERS_M:
            inside = on_board & (np.hypot(p[..., 0] - c[0], p[..., 1] - c[1]) <= RADIUS_M)
            a[inside] = 0.9
        for k, (_, _, rgb) in enumerate(self.meshes):
            a[gid == k + 1] = rgb
        return a


def render_depth(scene: Scene, T_board_depth: np.ndarray, noise_m_at_1m: float = 0.0,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """(480, 640) float32 metres, Kinect-like noise sigma = noise_m_at_1m * z^2."""
    z = scene.cast(T_board_depth, K_DEPTH, (480, 640))["depth"]
    if noise_m_at_1m:
        rng = rng or np.random.default_rng(0)
        z = np.where(z > 0, z + rng.normal(0, 1, z.shape) * noise_m_at_1m * z * z, 0).astype(np.float32)
    return z


def render_ir(scene: Scene, T_board_depth: np.ndarray) -> np.ndarray:
    """(488, 640) uint16 IR counts: albedo * cos / d^2 under a light at the camera."""
    hit = scene.cast(T_board_depth, K_IR, (488, 640))
    cos = np.clip(-(hit["normal"] * hit["dir"]).sum(-1), 0, 1)
    d2 = np.maximum(hit["depth"], 1e-3) ** 2
    x = scene.albedo(hit)[..., 1] * cos / d2 * 250.0
    return np.clip(np.rint(x + 20), 0, 1023).astype(np.uint16)


def render_rgb(scene: Scene, T_board_depth: np.ndarray, light=(0.8, 0.75, 0.7)) -> np.ndarray:
    """(480, 640, 3) uint8 linear RGB, Lambertian under uniform ambient light of colour ``light``."""
    hit = scene.cast(T_board_depth @ T_DEPTH_RGB, K_RGB, (480, 640))
    cos = np.clip(-(hit["normal"] * hit["dir"]).sum(-1), 0, 1)[..., None]
    img = scene.albedo(hit) * (0.5 + 0.5 * cos) * np.asarray(light) * 255
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- checks of the stand-in

def test_look_at_and_depth_of_the_board():
    T = look_at([0, 0, 0.6], [0, 0, 0], up=(0, 1, 0))
    z = Scene().build().cast(T, K_DEPTH, (480, 640))["depth"]
    np.testing.assert_allclose(z[240, 320], 0.6, atol=1e-5)
    # Oblique view: the board's depth follows the plane equation.
    T = orbit(1, 0.6, 45)[0]
    hit = Scene().build().cast(T, K_DEPTH, (480, 640))
    ok = hit["gid"] == 0
    assert ok.mean() > 0.6
    np.testing.assert_allclose(hit["points"][ok][:, 2], 0, atol=1e-5)


def test_circles_are_white_on_black():
    T = look_at([0, 0, 0.7], [0, 0, 0], up=(0, 1, 0))
    sc = Scene().build()
    ir = render_ir(sc, T)
    # Circle 1 at board (0.15, 0.15): camera x = 0.15, y = -0.15 (camera y is board -y here).
    col, row = 319.5 + 580 * 0.15 / 0.7, 243.5 - 580 * 0.15 / 0.7
    assert ir[int(round(row)), int(round(col))] > 400 > ir[243, 320]
    assert render_rgb(sc, T)[240, 320].max() < 20


def test_bunny_stands_on_the_board(meshes_dir):
    v, f = bunny_vertices_faces(meshes_dir)
    assert abs(v[:, 2].min()) < 1e-9 and abs(v[:, 2].max() - 0.12) < 1e-9
    assert np.abs(v[:, :2]).max() < 0.1
    with pytest.raises(IndexError):
        f[len(f)]


class SceneSource:
    """A FrameSource over pre-rendered shots [(phase, t, {stream: image})] in time order."""

    def __init__(self, meta_: dict, shots: list):
        self.meta = meta_
        self._frames = []
        for phase, t, images in shots:
            for stream, data in images.items():
                self._frames.append((phase, t, stream, data))

    def __len__(self) -> int:
        return len(self._frames)

    def frames(self, phase=None, streams=None, start=0):
        from appfusion.core.frames import Frame

        for i, (ph, t, s, data) in enumerate(self._frames):
            if i >= start and (phase is None or ph == phase) and (streams is None or s in streams):
                yield Frame(i, t, ph, s, data)


def depth_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> the depth-mm encoding (uint16, 0 = no reading)."""
    return np.clip(np.rint(depth_m * 1000), 0, 65535).astype(np.uint16)
