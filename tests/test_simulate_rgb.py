"""Virtual Kinect RGB: environment integrals against known answers, Bayer mosaic against the
linear render, marker circles where their 3D positions project, drifting exposure."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core import sphere_map
from appfusion.core.calib.depth import intrinsics
from appfusion.core.kinect.decode import demosaic_grbg
from appfusion.core.simulate import environment as E
from appfusion.core.simulate.envlight import EnvLighting
from appfusion.core.simulate.reflectance import normalize, ward
from appfusion.core.simulate.session import VirtualKinect
from appfusion.core.simulate.trajectory import look_at


@pytest.fixture(scope="module")
def vk():
    return VirtualKinect("three-materials", seed=3, frames=16)


def test_equirect_convention_matches_sphere_map():
    d = E.pixel_directions(16, 32)
    assert np.allclose(d, sphere_map.equirect_directions(16, 32), atol=1e-12)
    assert np.allclose(E.pixel_solid_angles(16, 32), sphere_map.equirect_solid_angles(16, 32))
    # +z is the top row; azimuth -pi is the left edge and runs toward +y
    row, col = E.direction_to_pixel(np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]]), 16, 32)
    assert row[0] == 0 and row[1] == 8 and col[1] == 16 and col[2] == 24


def test_uniform_environment_known_answers():
    light = EnvLighting(E.uniform(32, (0.7, 0.7, 0.7)))
    n = normalize(np.random.default_rng(0).normal(size=(50, 3)))
    assert np.allclose(light.diffuse(n), 0.7, rtol=2e-3)
    # specular under uniform light = 0.7 x the Ward lobe's directional albedo (brute force)
    d = E.pixel_directions(512, 1024).reshape(-1, 3)
    dw = E.pixel_solid_angles(512, 1024).reshape(-1)
    rng = np.random.default_rng(1)
    for alpha, theta_o in ((0.05, 0.3), (0.2, 0.8), (0.5, 0.5)):
        wo = np.array([np.sin(theta_o), 0.0, np.cos(theta_o)])
        nz = np.array([0.0, 0.0, 1.0])
        brute = (ward(alpha, nz, d, wo) * np.clip(d[:, 2], 0, None) * dw).sum()
        s = light.specular(np.tile(nz, (4000, 1)), np.tile(wo, (4000, 1)), np.full(4000, alpha), rng)
        assert abs(s[:, 0].mean() / (0.7 * brute) - 1) < 0.01, (alpha, s[:, 0].mean(), 0.7 * brute)


def test_specular_integral_in_the_office_matches_brute_force():
    env = E.office(64)
    light = EnvLighting(env)
    d = E.pixel_directions(64, 128).reshape(-1, 3)
    dw = E.pixel_solid_angles(64, 128).reshape(-1)
    L = env.reshape(-1, 3)
    rng = np.random.default_rng(2)
    for alpha in (0.05, 0.2, 0.5):
        n = normalize(np.array([0.3, -0.2, 1.0]))
        wo = normalize(np.array([-0.5, 0.4, 0.8]))
        brute = (L * (ward(alpha, n, d, wo) * np.clip(d @ n, 0, None) * dw)[:, None]).sum(0)
        s = light.specular(np.tile(n, (3000, 1)), np.tile(wo, (3000, 1)), np.full(3000, alpha), rng).mean(0)
        assert np.allclose(s, brute, rtol=0.02), (alpha, s, brute)


def _shot(vk, T, t=1.0):
    r = vk.renderer("albedo")
    return r.rgb(T, t, np.random.default_rng(4))


def test_bayer_demosaics_to_the_linear_render_within_noise(vk):
    T = look_at(np.array([0.3, -0.35, 0.45]), np.array([0.0, 0.0, 0.05]))
    s = _shot(vk, T)
    ref = 255.0 * s.radiance * s.gain
    got = demosaic_grbg(s.mosaic).astype(float)
    m = vk.rgb_model
    # smooth, unclipped pixels: the reference varies by under a count within 2 px
    pad = np.pad(ref, ((2, 2), (2, 2), (0, 0)), mode="edge")
    spread = np.zeros(ref.shape[:2])
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            spread = np.maximum(spread, np.abs(pad[2 + dy:2 + dy + 480, 2 + dx:2 + dx + 640] - ref).max(-1))
    ok = (spread < 1.0) & (ref.max(-1) < 250)
    assert ok.mean() > 0.3
    sigma = np.sqrt(m.read_sigma ** 2 + m.shot_factor * ref + 1 / 12)
    z = ((got - ref) / sigma)[ok]
    assert abs(z.mean()) < 0.1 and z.std() < 1.1, (z.mean(), z.std())
    # the mosaic really is GRBG: row 0 starts G R, row 1 B G
    lin = 255 * s.radiance * s.gain
    for (y, x), c in (((0, 0), 1), ((0, 1), 0), ((1, 0), 2), ((1, 1), 1)):
        sl = s.mosaic[y::2, x::2].astype(float) - lin[y::2, x::2, c]
        assert abs(np.median(sl)) < 1.0


def test_marker_circles_are_where_they_project(vk):
    import cv2

    T = look_at(np.array([0.12, -0.25, 0.7]), np.array([0.0, 0.0, 0.0]))  # steep: the sphere hides no circle
    s = _shot(vk, T)
    img = demosaic_grbg(s.mosaic).astype(float).mean(-1)
    n, labels, stats, cents = cv2.connectedComponentsWithStats((img > 50).astype(np.uint8))
    K = intrinsics(vk.meta["rgb"])
    T_board_rgb = T @ np.asarray(vk.meta["rgb"]["T_depth_rgb"])
    seen = 0
    for cx, cy in vk.meta["markers"]["centers_m"]:
        q = np.linalg.inv(T_board_rgb) @ np.array([cx, cy, 0.0, 1.0])
        u, v = K[0, 0] * q[0] / q[2] + K[0, 2], K[1, 1] * q[1] / q[2] + K[1, 2]
        if not (20 < u < 620 and 20 < v < 460):
            continue
        seen += 1
        dist = np.hypot(cents[1:, 0] - u, cents[1:, 1] - v)
        k = np.argmin(dist)
        assert dist[k] < 1.0 and stats[k + 1, cv2.CC_STAT_AREA] > 50, (u, v, cents[k + 1])
    assert seen == 4


def test_exposure_and_white_balance_drift_and_are_recorded(vk):
    T = look_at(np.array([0.0, -0.45, 0.6]), np.array([0.0, 0.0, 0.0]))
    a, b = _shot(vk, T, t=1.0), _shot(vk, T, t=9.0)
    assert not np.allclose(a.gain, b.gain, rtol=0.02)
    # white circle pixels scale by the recorded gain ratio per channel
    white = a.radiance.mean(-1) > 0.5 * a.radiance.mean(-1).max()
    ra = demosaic_grbg(a.mosaic)[white].mean(0)
    rb = demosaic_grbg(b.mosaic)[white].mean(0)
    assert np.allclose(rb / ra, b.gain / a.gain, rtol=0.03)
