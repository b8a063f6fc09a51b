import numpy as np
import pytest

from appfusion.core.calib import ir_noise, ir_response
from appfusion.core.calib.ir_response import SheetView


def _views(rng, gamma=0.9, k=1.6, theta=2.8, c=700.0, bg=8.0, dists=(0.5, 0.7, 0.9, 1.1, 1.3), n=40_000):
    """Sheet views from the architecture's IR model, with read and shot noise."""
    views = []
    for d in dists:
        g = (rng.gamma(k, theta, n) + 3.4) / 57.7
        # a sheet facing the sensor, slightly off-axis pixels: d_e and cos_i vary
        off = rng.uniform(0, 0.25, n) * d
        d_e = np.hypot(d, off)
        cos_i = d / d_e
        sig = c * (g * cos_i / d_e**2) ** gamma
        y = np.clip(np.rint(bg + sig + np.sqrt(1 + 0.5 * sig) * rng.normal(size=n)), 0, 1023)
        views.append(SheetView(y, d_e**2 / cos_i, d))
    return views


def test_histogram_mode_known_answer():
    v = np.array([1, 2, 2, 3, 3, 3, 7, 7])
    assert ir_noise.histogram_mode(v) == 3.5  # bin [3, 4)
    with pytest.raises(ValueError, match="finite"):
        ir_noise.histogram_mode(np.array([np.nan]))


def test_background_level_from_dark_frames():
    rng = np.random.default_rng(0)
    frames = np.clip(np.rint(8.0 + rng.normal(0, 1.0, (20, 120, 160))), 0, 1023)
    level, sigma = ir_noise.background_level(frames)
    assert abs(level - 8.0) < 0.5 and abs(sigma - 1.0) < 0.1
    with pytest.raises(ValueError, match="frames"):
        ir_noise.background_level(frames[0])


def test_background_from_unlit_pixels():
    rng = np.random.default_rng(1)
    ir = np.rint(8 + rng.normal(0, 1, (488, 640)))
    depth = np.zeros((480, 640), np.float32)
    depth[100:300, 100:400] = 0.6
    ir[110:300, 100:400] = 300  # lit where there is depth
    K = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])
    Ki = K.copy()
    Ki[1, 2] = 243.5
    level, how = ir_noise.background_from_unlit(ir, depth, Ki, K)
    assert abs(level - 8.0) <= 1.0 and "without depth" in how


def test_response_recovers_gamma_k_theta():
    rng = np.random.default_rng(2)
    views = _views(rng)
    gamma, grid, cost = ir_response.gamma_by_stationarity(views, 8.0)
    assert abs(gamma - 0.9) < 0.01
    assert cost[np.argmin(np.abs(grid - 0.8))] > 10 * cost.min()
    r = ir_response.calibrate_response(views, 8.0)
    assert abs(r.gamma - 0.9) < 0.01
    assert abs(r.k - 1.6) < 0.15 and abs(r.theta - 2.8) < 0.3
    assert abs(r.gain_c - 700) / 700 < 0.05
    other = ir_response.calibrate_response(_views(rng, gamma=0.8, k=2.0, theta=2.0, c=500), 8.0)
    assert abs(other.gamma - 0.8) < 0.01 and abs(other.k - 2.0) < 0.2 and abs(other.theta - 2.0) < 0.25


def test_response_needs_two_distances():
    rng = np.random.default_rng(3)
    with pytest.raises(ValueError, match="two or more distances"):
        ir_response.gamma_by_stationarity(_views(rng, dists=(0.7,)), 8.0)


def test_sheet_view_geometry():
    # A fronto-parallel sheet at 0.8 m: d_e^2 / cos_i at the centre pixel is d_e^3 / z.
    K = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])
    depth = np.full((480, 640), 0.8, np.float32)
    ir = np.full((488, 640), 200.0)
    e = np.array([0.075, 0.0, 0.0])
    v = ir_response.sheet_view(ir, depth, K, K, e)
    assert abs(v.distance_m - 0.8) < 1e-6
    d_e = np.hypot(0.8, 0.075)
    # the pixel facing the emitter head-on: d_e = 0.8, cos_i = 1
    assert abs(v.r.min() - 0.64) < 2e-3 and abs(v.r.max() - d_e**3 / 0.8) > 0.1
    with pytest.raises(ValueError, match="calibration frame 7"):
        ir_response.sheet_view(ir, np.zeros_like(depth), K, K, e, frame="7")
