"""Marker detection, board pose and capture box against the ray-cast scene's ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from appfusion.core.geometry.markers import (MarkerError, board_pose, box_mask, box_overflow, crop_mesh,
                                             detect_circles, fit_rigid, match_circles)
from test_geometry_scene import (K_DEPTH, K_IR, K_RGB, T_DEPTH_RGB, Scene, bunny_vertices_faces, meta, orbit,
                                 render_depth, render_ir, render_rgb)

MARKERS = meta()["markers"]


def _angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def scene():
    v, f = bunny_vertices_faces(shared_path("data", "meshes"))
    return Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()


def test_fit_rigid_recovers_a_transform():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(10, 3))
    T = orbit(1)[0]
    Q = P @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(fit_rigid(P, Q), T, atol=1e-9)


@pytest.mark.parametrize("k", [0, 7, 15, 22])
def test_board_pose_from_ir_and_depth_within_2mm_and_half_a_degree(scene, k):
    poses = orbit(30, 0.6, 45)
    T = poses[k]
    ir = render_ir(scene, T)
    depth = render_depth(scene, T, noise_m_at_1m=0.003, rng=np.random.default_rng(k))
    circles = detect_circles(ir)
    assert len(circles) >= 4
    bp = board_pose(np.array([c.center_px for c in circles]), K_IR, depth, K_DEPTH, MARKERS,
                    T_board_cam_hint=poses[k - 1] if k else None, frame=f"frame {k}")
    err_mm = 1000 * np.linalg.norm(bp.T_board_cam[:3, 3] - T[:3, 3])
    err_deg = _angle_deg(bp.T_board_cam[:3, :3].T @ T[:3, :3])
    assert err_mm < 2.0 and err_deg < 0.5, (err_mm, err_deg)
    # Circle 1 really is the one at layout position 1.
    c1_board = bp.T_board_cam[:3, :3] @ bp.centers_cam[0] + bp.T_board_cam[:3, 3]
    np.testing.assert_allclose(c1_board[:2], MARKERS["centers_m"][0], atol=0.003)


@pytest.mark.parametrize("hidden", [0, 2])
def test_three_circles_and_the_plane_give_the_board(scene, hidden):
    T = orbit(30, 0.6, 45)[7]
    ir = render_ir(scene, T).astype(np.float32)
    X = np.r_[MARKERS["centers_m"][hidden], 0.0, 1.0]
    P = (np.linalg.inv(T) @ X)[:3]
    u, v = (K_IR[:2, :2] @ (P[:2] / P[2]) + K_IR[:2, 2]).astype(int)
    ir[max(0, v - 40):v + 40, max(0, u - 40):u + 40] = 20          # that circle hidden (a hand, the object)
    circles = detect_circles(ir)
    depth = render_depth(scene, T, noise_m_at_1m=0.003, rng=np.random.default_rng(1))
    bp = board_pose(np.array([c.center_px for c in circles]), K_IR, depth, K_DEPTH, MARKERS,
                    T_board_cam_hint=orbit(30, 0.6, 45)[6])
    assert 1000 * np.linalg.norm(bp.T_board_cam[:3, 3] - T[:3, 3]) < 2.0
    assert _angle_deg(bp.T_board_cam[:3, :3].T @ T[:3, :3]) < 0.5
    # The hidden circle's centre comes from the fit, the others as measured.
    c = bp.T_board_cam[:3, :3] @ bp.centers_cam[hidden] + bp.T_board_cam[:3, 3]
    np.testing.assert_allclose(c[:2], MARKERS["centers_m"][hidden], atol=0.003)


def test_matching_circles_to_a_predicted_pose(scene):
    T = orbit(30, 0.6, 45)[6]   # (from view 3 the bunny cuts circle 2, which is then rightly left out)
    circles = detect_circles(render_ir(scene, T))
    C = np.array([c.center_px for c in circles])
    A = np.array([c.area_px for c in circles])
    labels, px = match_circles(C, K_IR, T, MARKERS, A)
    assert list(labels) == [0, 1, 2, 3]
    # Each matched centre lies on its circle's projection; a blob of half the disc's area
    # (a circle cut by an edge: its centroid is shifted) is not taken.
    X = np.c_[np.asarray(MARKERS["centers_m"]), np.zeros(4), np.ones(4)]
    Pc = (np.linalg.inv(T) @ X.T).T[:, :3]
    uv = Pc[:, :2] / Pc[:, 2:] * [K_IR[0, 0], K_IR[1, 1]] + K_IR[:2, 2]
    np.testing.assert_allclose(px, uv, atol=1.0)
    cut = A.copy()
    cut[np.argmin(np.linalg.norm(C - uv[1], axis=1))] *= 0.5
    assert 1 not in match_circles(C, K_IR, T, MARKERS, cut)[0]
    # A pose a full circle spacing off matches nothing.
    T_off = T.copy()
    T_off[:3, 3] += T[:3, 0] * 0.3
    assert len(match_circles(C, K_IR, T_off, MARKERS, A)[0]) == 0


def test_board_pose_from_rgb_uses_the_rgb_camera(scene):
    T_board_depth = orbit(12, 0.6, 45)[3]
    rgb = render_rgb(scene, T_board_depth)
    depth = render_depth(scene, T_board_depth)
    circles = detect_circles(rgb)
    bp = board_pose(np.array([c.center_px for c in circles]), K_RGB, depth, K_DEPTH, MARKERS,
                    T_depth_img=T_DEPTH_RGB, T_board_cam_hint=T_board_depth)
    T_true = T_board_depth @ T_DEPTH_RGB
    assert np.linalg.norm(bp.T_board_cam[:3, 3] - T_true[:3, 3]) < 0.002


def test_no_markers_is_reported():
    dark = np.full((488, 640), 30, np.uint16)
    assert detect_circles(dark) == []
    with pytest.raises(MarkerError, match="frame 9: found 0 of the 4"):
        board_pose(np.zeros((0, 2)), K_IR, np.ones((480, 640), np.float32), K_DEPTH, MARKERS, frame="frame 9")


def test_wrong_layout_is_rejected(scene):
    T = orbit(10, 0.6, 45)[0]
    circles = detect_circles(render_ir(scene, T))
    bad = dict(MARKERS, centers_m=[[0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1], [0.1, -0.1]])
    with pytest.raises(MarkerError, match="do not match markers.centers_m"):
        board_pose(np.array([c.center_px for c in circles]), K_IR, render_depth(scene, T), K_DEPTH, bad)


def test_box_mask_crop_and_overflow():
    P = np.array([[0, 0, 0.1], [0.2, 0, 0.1], [0, 0, -0.01], [0, 0, 0.4], [0.1, 0.1, 0.2]])
    np.testing.assert_array_equal(box_mask(P, [0.25, 0.25, 0.35]), [True, False, False, False, True])
    V = np.array([[0, 0, 0.1], [0.01, 0, 0.1], [0, 0.01, 0.1], [0.3, 0, 0.1]], float)
    F = np.array([[0, 1, 2], [1, 3, 2]])
    v2, f2 = crop_mesh(V, F, box_mask(V, [0.25, 0.25, 0.35]))
    assert len(v2) == 3 and f2.tolist() == [[0, 1, 2]]
    inside = np.array([[0, 0, 0.05]] * 90)
    outside = np.array([[0.14, 0, 0.05]] * 10)
    assert box_overflow(np.concatenate([inside, outside]), [0.25, 0.25, 0.35], 0.003) == pytest.approx(0.1)


def test_a_blob_on_something_in_front_of_a_circle_is_not_an_anchor():
    # A mirror ball mirrors a lamp as a bright round blob; where it lies over a circle the ball
    # hides, matching it to that circle would turn the pose about the ball's axis.
    from appfusion.core.geometry.tracking import MarkerView
    from test_geometry_scene import CENTERS_M, RADIUS_M, render_depth, sphere_vertices_faces

    T_board_depth = orbit(8, 0.6, 50)[2]
    T_board_rgb = T_board_depth @ T_DEPTH_RGB
    c0 = np.r_[CENTERS_M[0], 0.0]
    ball = c0 + 0.4 * (T_board_rgb[:3, 3] - c0)
    depth_m = render_depth(Scene(meshes=[(*sphere_vertices_faces(ball, 2.5 * RADIUS_M), (1, 1, 1))]).build(),
                           T_board_depth)
    X = np.c_[np.asarray(CENTERS_M), np.zeros(4), np.ones(4)]
    P = (np.linalg.inv(T_board_rgb) @ X.T).T
    px = P[:, :2] / P[:, 2:3] * [K_RGB[0, 0], K_RGB[1, 1]] + K_RGB[:2, 2]   # circle 0's is on the ball
    view = MarkerView(px, None, K_RGB, T_DEPTH_RGB)
    markers = meta()["markers"]
    assert sorted(view.anchors(markers, np.eye(4), T_board_depth).label) == [0, 1, 2, 3]
    kept = view.anchors(markers, np.eye(4), T_board_depth, depth_m, K_DEPTH)
    assert sorted(kept.label) == [1, 2, 3]
    np.testing.assert_allclose(kept.point_world[:, :2], np.asarray(CENTERS_M)[kept.label], atol=1e-9)


def test_a_turn_about_a_ball_is_found_from_two_circles_beside_its_highlight():
    # A sweep that outruns the motion model leaves the pose behind by a turn about the ball
    # on the board, which depth cannot see; two circles and the emitter's highlight on the
    # ball (a bright blob, in front of the board) are all the IR image shows.
    from appfusion.core.geometry.tracking import MarkerView, turn_to_circles, turned_about_board
    from test_geometry_scene import CENTERS_M, render_depth, sphere_vertices_faces

    ball_c, ball_r = np.array([0.0, 0.0, 0.06]), 0.06
    T_true = orbit(8, 0.5, 35)[1]
    depth_m = render_depth(Scene(meshes=[(*sphere_vertices_faces(ball_c, ball_r), (1, 1, 1))]).build(), T_true)
    X = np.c_[np.asarray(CENTERS_M), np.zeros(4), np.ones(4)]
    P = (np.linalg.inv(T_true) @ X.T).T
    px = P[:, :2] / P[:, 2:3] * [K_IR[0, 0], K_IR[1, 1]] + K_IR[:2, 2]
    front = np.linalg.inv(T_true) @ np.r_[ball_c + ball_r * (T_true[:3, 3] - ball_c) / np.linalg.norm(
        T_true[:3, 3] - ball_c), 1.0]
    glint = front[:2] / front[2] * [K_IR[0, 0], K_IR[1, 1]] + K_IR[:2, 2]
    seen = np.argsort(P[:, 2])[:2]                  # the two nearest circles
    view = MarkerView(np.vstack([px[seen], glint]), None, K_IR, np.eye(4))
    T_behind = turned_about_board(np.eye(4), T_true, -14.0)
    assert len(view.anchors(MARKERS, np.eye(4), T_behind, depth_m, K_DEPTH) or []) < 2
    T_found, anchors = turn_to_circles(view, MARKERS, np.eye(4), T_behind, depth_m, K_DEPTH)
    assert sorted(anchors.label) == sorted(seen)
    # Within one step of the search (2 degrees) of the true pose, about the board's axis.
    R = T_found[:3, :3].T @ T_true[:3, :3]
    assert _angle_deg(R) <= 1.01
    lever_m = np.linalg.norm(T_true[:2, 3])
    assert np.linalg.norm(T_found[:3, 3] - T_true[:3, 3]) <= lever_m * np.radians(1.01)
    # Nothing is found when no circle is there, only the highlight.
    assert turn_to_circles(MarkerView(glint[None], None, K_IR, np.eye(4)), MARKERS, np.eye(4), T_behind,
                           depth_m, K_DEPTH) is None


def test_a_board_far_from_the_prediction_is_refused_when_asked(scene):
    # Blobs that are not circles (a glossy object's highlights) can make a board far from
    # where the sweep is; no quarter-turn labelling brings a 60 degree tilt within 45.
    from appfusion.core.geometry.tracking import MarkerView

    T = orbit(10, 0.6, 45)[2]
    circles = detect_circles(render_ir(scene, T))
    view = MarkerView(np.array([c.center_px for c in circles]), np.array([c.area_px for c in circles]),
                      K_IR, np.eye(4))
    depth = render_depth(scene, T)
    a = np.radians(60.0)
    tilt = np.eye(4)
    tilt[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    hint = tilt @ T
    T_any = view.board(depth, meta(), hint, "frame 3", predicted=False)
    assert np.linalg.norm(T_any[:3, 3] - T[:3, 3]) < 0.003
    assert view.board(depth, meta(), hint, "frame 3", predicted=False, max_turn_deg=45.0) is None
    T_near = view.board(depth, meta(), T, "frame 3", predicted=False, max_turn_deg=45.0)
    assert np.linalg.norm(T_near[:3, 3] - T[:3, 3]) < 0.003
