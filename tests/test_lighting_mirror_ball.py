"""Mirror ball to environment map, and RGB white calibration, against known answers."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.lighting.mirror_ball import (EnvAccumulator, ball_pixels, equirect, fill_holes,
                                                 squares_from_image, squares_image)
from appfusion.core.lighting.white_calib import calibrate, reference_white
from appfusion.core.sphere_map import squares_to_sphere, texel_uv
from test_geometry_scene import (K_RGB, T_DEPTH_RGB, Scene, look_at, meta, orbit, render_rgb,
                                 sphere_vertices_faces)

CENTER, RADIUS = np.array([0.0, 0.0, 0.05]), 0.05


def env(d):
    """A smooth sky-ish environment with a warm sun, (M, 3) radiance for directions (M, 3)."""
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    sun = np.exp(-(1 - d @ np.array([0.5, 0.3, 0.81]) / np.linalg.norm([0.5, 0.3, 0.81])) / 0.02)
    base = 0.3 + 0.2 * d[..., 2:3] + 0.1 * d[..., 0:1]
    return base * [0.9, 1.0, 1.1] + sun[..., None] * [3.0, 2.5, 2.0]


def render_ball(T_board_cam):
    """Independent renderer: open3d ray cast of a sphere mesh, mirror reflection of env()."""
    sc = Scene(meshes=[(*sphere_vertices_faces(CENTER, RADIUS, 200), (1, 1, 1))]).build()
    hit = sc.cast(T_board_cam, K_RGB, (480, 640))
    on = hit["gid"] == 1
    d = hit["dir"][on]
    n = (hit["points"][on] - CENTER) / RADIUS     # exact sphere normal at the mesh hit
    r = d - 2 * (d * n).sum(1, keepdims=True) * n
    img = np.zeros((480, 640, 3))
    img[on] = env(r)
    return img


def lum(x):
    return x @ np.array([0.2126, 0.7152, 0.0722])


def test_environment_from_an_orbit_matches_the_truth_within_10_percent():
    acc = EnvAccumulator(64)
    for T in orbit(24, 0.5, 35, target=CENTER):
        img = render_ball(T)
        flat, refl, w = ball_pixels(T, K_RGB, img.shape[:2], CENTER, RADIUS)
        acc.add(refl, img.reshape(-1, 3)[flat], w)
    sq, wt = acc.squares()
    dirs = squares_to_sphere(np.repeat([0, 1], 64 * 64).reshape(2, 64, 64), np.stack([texel_uv(64)] * 2))
    truth = env(dirs.reshape(-1, 3)).reshape(2, 64, 64, 3)
    seen = wt > 0
    assert seen[0].mean() > 0.9          # the upper hemisphere is seen from an orbit above
    L, Lt = lum(sq[seen]), lum(truth[seen])
    rel = np.sqrt(((L - Lt) ** 2).mean()) / Lt.mean()
    assert rel < 0.10, rel
    assert np.isfinite(sq).all() and equirect(sq).shape == (256, 512, 3)


def test_reflection_direction_and_weight_at_the_ball_centre():
    T = look_at([0, -0.5, 0.05], CENTER, up=(0, 0, 1))
    flat, refl, w = ball_pixels(T, K_RGB, (480, 640), CENTER, RADIUS)
    centre = np.argmax(w)
    # Straight at the ball: the mirror sends the view back to the camera, weight 1.
    np.testing.assert_allclose(refl[centre], [0, -1, 0], atol=0.03)
    assert w[centre] > 0.999 and (w > 0).all()
    # An occluder in front of the ball hides it.
    depth = np.full((480, 640), 0.2, np.float32)
    assert len(ball_pixels(T, K_RGB, (480, 640), CENTER, RADIUS, depth_cam=depth)[0]) == 0


def test_fill_holes_and_square_image_round_trip():
    img = np.ones((8, 8, 3))
    seen = np.ones((8, 8), bool)
    seen[2:4, 2:4] = False
    img[~seen] = 0
    out = fill_holes(img, seen)
    np.testing.assert_allclose(out, 1)
    sq = np.random.default_rng(0).random((2, 8, 8, 3)).astype(np.float32)
    np.testing.assert_array_equal(squares_from_image(squares_image(sq)), sq)
    with pytest.raises(ValueError, match="squares image"):
        squares_from_image(np.zeros((8, 8, 3)))


def test_white_calibration_from_the_circles():
    sc = Scene().build()
    T_board_depth = orbit(8, 0.6, 50)[2]
    rgb = render_rgb(sc, T_board_depth, light=(0.8, 0.6, 0.4)).astype(np.float32)
    white, n = reference_white(rgb, T_board_depth @ T_DEPTH_RGB, K_RGB, meta()["markers"])
    assert n == 4
    # Circles: albedo 0.9 x light x (0.5 + 0.5 cos 40 deg) x 255 -> the light's colour ratios.
    np.testing.assert_allclose(white / white[0], [1, 0.75, 0.5], atol=0.02)
    cal = calibrate(rgb, white)
    assert cal.dtype == np.float32 and abs(cal.max() - 1) < 0.1
    # Looking away from the board: no reference, reported as None.
    away = look_at([0, 0, 0.5], [0, 2.0, 0.6])
    assert reference_white(rgb, away, K_RGB, meta()["markers"]) == (None, 0)


def test_white_calibration_leaves_out_a_circle_that_something_hides():
    from test_geometry_scene import CENTERS_M, K_DEPTH, RADIUS_M, render_depth

    T_board_depth = orbit(8, 0.6, 50)[2]
    T_board_rgb = T_board_depth @ T_DEPTH_RGB
    # A green ball 40 % of the way from circle 0 to the camera hides that circle.
    c0 = np.r_[CENTERS_M[0], 0.0]
    centre = c0 + 0.4 * (T_board_rgb[:3, 3] - c0)
    sc = Scene(meshes=[(*sphere_vertices_faces(centre, 2.5 * RADIUS_M), (0.1, 0.6, 0.2))]).build()
    light = (0.8, 0.6, 0.4)
    rgb = render_rgb(sc, T_board_depth, light=light).astype(np.float32)
    depth_m = render_depth(sc, T_board_depth)
    markers = meta()["markers"]
    white, n = reference_white(rgb, T_board_rgb, K_RGB, markers, depth_m=depth_m, K_depth=K_DEPTH,
                               T_rgb_depth=np.linalg.inv(T_DEPTH_RGB))
    assert n == 3
    np.testing.assert_allclose(white / white[0], [1, 0.75, 0.5], atol=0.02)
    # Without the depth test the ball's green is averaged in as "white".
    white_blind, n_blind = reference_white(rgb, T_board_rgb, K_RGB, markers)
    assert n_blind == 4 and abs(white_blind[1] / white_blind[0] - 0.75) > 0.05
