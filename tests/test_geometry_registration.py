"""Known-answer tests for project_visible."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.geometry.registration import nearest_pixel, project_visible

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
SHAPE = (480, 640)


def looking_down(height_m: float, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """T_board_cam of a camera at (x, y, height) looking straight down at the board (z up)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, height_m]
    return T


def plane(z: float, half: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-half, half, n)
    X, Y = np.meshgrid(g, g)
    P = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    N = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    return P, N


def test_pixels_of_a_plane_facing_the_camera():
    # Points 1 mm apart at 0.5 m: 1 pixel apart at f = 500.
    P, N = plane(0.0, 0.05, 101)
    idx, pix = project_visible(P, N, looking_down(0.5), K, SHAPE)
    assert len(idx) == len(P)
    assert idx.dtype == np.int64 and pix.dtype == np.int32 and pix.shape == (len(P), 2)
    # Board (x, y) -> camera (x, -y, 0.5) -> col = 319.5 + 1000 x, row = 239.5 - 1000 y.
    exp_col = np.floor(319.5 + 1000 * P[:, 0] + 0.5)
    exp_row = np.floor(239.5 - 1000 * P[:, 1] + 0.5)
    np.testing.assert_array_equal(pix[:, 0], exp_col)
    np.testing.assert_array_equal(pix[:, 1], exp_row)
    assert pix[np.argmin(np.abs(P[:, 0]) + np.abs(P[:, 1])), 0] in (319, 320)
    # subpixel: where each point projects, whose nearest pixel is the one above
    idx_s, uv = project_visible(P, N, looking_down(0.5), K, SHAPE, subpixel=True)
    assert np.array_equal(idx_s, idx) and uv.dtype == np.float32
    np.testing.assert_allclose(uv[:, 0], 319.5 + 1000 * P[:, 0], atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], 239.5 - 1000 * P[:, 1], atol=1e-3)
    np.testing.assert_array_equal(nearest_pixel(uv), pix)


def test_back_facing_and_grazing_points_are_rejected():
    P, N = plane(0.0, 0.05, 21)
    idx, _ = project_visible(P, -N, looking_down(0.5), K, SHAPE)
    assert len(idx) == 0
    # Normals tilted 60 degrees from the view axis: cos = 0.5.
    tilt = np.tile([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)], (len(P), 1))
    c = np.array([0.0, 0.0])
    near_axis = np.linalg.norm(P[:, :2] - c, axis=1) < 0.002
    idx_lo, _ = project_visible(P, tilt, looking_down(0.5), K, SHAPE, min_cos=0.4)
    idx_hi, _ = project_visible(P, tilt, looking_down(0.5), K, SHAPE, min_cos=0.6)
    assert set(np.flatnonzero(near_axis)) <= set(idx_lo)
    assert not set(np.flatnonzero(near_axis)) & set(idx_hi)


def test_points_outside_the_image_or_behind_the_camera_are_rejected():
    P = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.0, 0.7]])
    N = np.tile([0.0, 0.0, 1.0], (3, 1))
    idx, _ = project_visible(P, N, looking_down(0.5), K, SHAPE)
    # 0.4 m off-axis at 0.5 m depth is 400 px from the centre: outside; z = 0.7 is behind.
    assert idx.tolist() == [0]


def test_zbuffer_hides_a_sparse_surface_behind_another():
    front, nf = plane(0.0, 0.05, 41)          # 2.5 mm spacing: 2.5 px holes at 0.5 m
    back, nb = plane(-0.05, 0.03, 37)
    P = np.concatenate([front, back]); N = np.concatenate([nf, nb])
    idx, _ = project_visible(P, N, looking_down(0.5), K, SHAPE)
    assert set(idx) == set(range(len(front)))
    # Without the hole-closing splat some back points would leak through the holes.
    idx1, _ = project_visible(P, N, looking_down(0.5), K, SHAPE, splat_px=1)
    assert (idx1 >= len(front)).any()


def test_measured_depth_on_another_grid_and_camera():
    """RGB-like camera offset from the depth camera, depth grid with its own K and 488 rows."""
    P, N = plane(0.0, 0.08, 81)
    T_board_depth = looking_down(0.6)
    T_depth_rgb = np.eye(4); T_depth_rgb[0, 3] = 0.025
    T_board_rgb = T_board_depth @ T_depth_rgb
    Kd = np.array([[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]])
    depth = np.full((488, 640), 0.6, np.float32)
    # A hand 10 cm in front of the board covers the left half of the depth image.
    depth[:, :320] = 0.5
    idx, pix = project_visible(P, N, T_board_rgb, K, SHAPE, depth_m=depth, K_depth=Kd,
                               T_cam_depth=np.linalg.inv(T_depth_rgb))
    # Depth camera sees board x at col 319.5 + 580 x / 0.6: the hand hides x < ~0.
    x_seen = P[idx, 0]
    assert x_seen.min() >= -0.0015 and len(idx) > 0.4 * len(P)
    # The pixels are the RGB camera's: camera x = board x - 0.025.
    np.testing.assert_array_equal(pix[:, 0], np.floor(319.5 + 500 * (x_seen - 0.025) / 0.6 + 0.5))
    # A depth hole (0 = no reading) hides the points there too.
    depth[:, 320:] = 0.0
    idx2, _ = project_visible(P, N, T_board_rgb, K, SHAPE, depth_m=depth, K_depth=Kd,
                              T_cam_depth=np.linalg.inv(T_depth_rgb))
    assert len(idx2) == 0


def test_depth_tolerance():
    P, N = plane(0.0, 0.02, 5)
    depth = np.full(SHAPE, 0.5 + 0.008, np.float32)
    assert len(project_visible(P, N, looking_down(0.5), K, SHAPE, depth_m=depth)[0]) == len(P)
    assert len(project_visible(P, N, looking_down(0.5), K, SHAPE, depth_m=depth, depth_tol_m=0.005)[0]) == 0


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="normals_board"):
        project_visible(np.zeros((4, 3)), np.zeros((3, 3)), np.eye(4), K, SHAPE)
    with pytest.raises(ValueError, match="T_board_cam"):
        project_visible(np.zeros((4, 3)), np.zeros((4, 3)), np.eye(3), K, SHAPE)
