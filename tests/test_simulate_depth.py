"""Virtual Kinect depth: noise sigma(z) against Khoshelham & Elberink, disparity round trip, holes."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.calib.depth import depth_to_metres, intrinsics
from appfusion.core.kinect.decode import DEPTH_NO_VALUE, pack_bits, unpack_depth11
from appfusion.core.recording.writer import default_meta
from appfusion.core.simulate.materials import Cluster, Material
from appfusion.core.simulate.meshes import sphere
from appfusion.core.simulate.render import Renderer
from appfusion.core.simulate.scene import Board, ObjectModel, Scene
from appfusion.core.simulate.sensor_depth import DepthModel
from appfusion.core.simulate.sensor_ir import IRModel
from appfusion.core.simulate.sensor_rgb import RGBModel
from appfusion.core.simulate.trajectory import look_at

META = default_meta()


def wall_renderer(obj=None):
    board = Board(np.zeros((4, 2)), size_m=6.0, markers=False)
    pattern = IRModel().make_pattern(np.random.default_rng(0))
    return Renderer(Scene(board, obj=obj), META, None, pattern, DepthModel(), IRModel(), RGBModel())


def tilted_view(z_m: float, tilt_deg: float = 25.0) -> np.ndarray:
    """Camera z_m in front of the wall (the plane z = 0), its axis tilted so disparity varies."""
    a = np.radians(tilt_deg)
    eye = np.array([0.0, 0.0, z_m])
    return look_at(eye, eye + np.array([np.sin(a), 0.0, -np.cos(a)]), up=(0.0, 1.0, 0.0))


@pytest.mark.parametrize("z_m", [0.6, 1.0, 1.5])
def test_sigma_of_z_matches_khoshelham_elberink(z_m):
    r = wall_renderer()
    depth, _ = r.depth_ir(tilted_view(z_m), np.random.default_rng(1), ir=False)
    zmap = depth_to_metres(depth, META["depth"])
    K = intrinsics(META["depth"])
    v, u = np.mgrid[140:340, 220:420]
    z = zmap[140:340, 220:420]
    ok = z > 0
    assert ok.mean() > 0.95
    # 1/z of a plane is linear in the normalised image coordinates
    A = np.stack([(u[ok] - K[0, 2]) / K[0, 0], (v[ok] - K[1, 2]) / K[1, 1], np.ones(ok.sum())], 1)
    coef, *_ = np.linalg.lstsq(A, 1.0 / z[ok], rcond=None)
    zfit = 1.0 / (A @ coef)
    resid = z[ok] - zfit
    sigma_measured = resid.std()
    sigma_model = 1.4e-3 * np.median(zfit) ** 2
    assert abs(sigma_measured / sigma_model - 1.0) < 0.2, (sigma_measured, sigma_model)


def test_disparity_round_trips_through_device_unpacking():
    r = wall_renderer()
    depth, _ = r.depth_ir(tilted_view(0.9), np.random.default_rng(2), ir=False)
    back = unpack_depth11(pack_bits(depth, 11))
    assert back.dtype == np.uint16 and np.array_equal(back, depth)
    # and the metric value is the true wall depth within quantisation and noise
    K = intrinsics(META["depth"])
    T = tilted_view(0.9)
    v, u = np.mgrid[0:480, 0:640]
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1) @ T[:3, :3].T
    z_true = -T[2, 3] / ray[..., 2]
    z = depth_to_metres(back, META["depth"])
    ok = z > 0
    step = 0.0030711016 * z_true[ok] ** 2
    assert np.percentile(np.abs(z[ok] - z_true[ok]) / step, 99) < 2.5


def test_emitter_shadow_and_grazing_holes():
    v, f = sphere(0.06, (0.0, 0.0, 0.06), 48)
    mat = Material(np.full((len(v), 3), 0.5), np.full(len(v), 0.5), np.zeros(len(v), np.int32),
                   [Cluster("m", 0.2, (0.0, 0.0, 0.0), 0.0)])
    r = wall_renderer(ObjectModel(v, f, mat))
    # looking straight down; the image's x axis is the board's +x, the emitter sits at +x
    T = look_at(np.array([0.0, 0.0, 0.7]), np.zeros(3), up=(0.0, 1.0, 0.0))
    assert T[0, 0] > 0.99
    depth, _ = r.depth_ir(T, np.random.default_rng(3), ir=False)
    row = depth[240]
    holes = np.flatnonzero(row == DEPTH_NO_VALUE)
    # the sphere's silhouette spans about x = 262..378; its shadow on the board lies on the
    # side away from the emitter (and a few grazing pixels line the silhouette)
    left, right = holes[holes < 262], holes[holes > 380]
    assert len(left) >= 3 and left.min() > 240 and len(right) == 0
    # grazing: a wall seen at 80 degrees loses most of its pixels, one seen head-on almost none
    head_on, _ = wall_renderer().depth_ir(tilted_view(1.0, 0.0), np.random.default_rng(4), ir=False)
    grazing, _ = wall_renderer().depth_ir(tilted_view(1.0, 80.0), np.random.default_rng(4), ir=False)
    assert (head_on == DEPTH_NO_VALUE).mean() < 0.001
    seen = grazing[:240] < DEPTH_NO_VALUE  # the upper half sees the wall far away at a grazing angle
    assert seen.mean() < 0.5
