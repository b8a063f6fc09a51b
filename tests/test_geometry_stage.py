"""The geometry stage end to end on the ray-cast scene, and its bad-input reports."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from appfusion.core.geometry.depth_scale import depth_metres_checked
from appfusion.core.session import Session, Settings
from conftest import shared_path
from test_geometry_scene import (Scene, SceneSource, bunny_vertices_faces, depth_mm, meta, orbit, render_depth,
                                 render_ir, sphere_vertices_faces)


def _session(offset=(0.0, 0.0), with_ir=True, n=16, ir_every=1):
    v, f = bunny_vertices_faces(shared_path("data", "meshes"))
    v = v + [offset[0], offset[1], 0]
    sc = Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()
    poses = orbit(300, 0.6, 40, target=(0, 0, 0.06))[:n]
    rng = np.random.default_rng(0)
    shots = []
    for k, T in enumerate(poses):
        imgs = {"depth": depth_mm(render_depth(sc, T, 0.002, rng))}
        if with_ir and k % ir_every == 0:
            imgs["ir"] = render_ir(sc, T)
        shots.append(("geometry", k / 30, imgs))
    src = SceneSource(meta(), shots)
    s = Session(src, Settings(n_points=5000, options={"geometry": {"voxel_m": 0.004}}))
    list(s.run_stage("geometry"))
    return s, poses, v


def test_stage_fuses_in_the_board_frame():
    # The circles are seen with every depth frame (depth and IR stream together).
    s, poses, v = _session()
    r = s.results["geometry"]
    assert r.board_found and len(r.lost_frame_ids) == 0 and len(r.frame_ids) == len(poses)
    err = np.linalg.norm(r.T_board_depth[:, :3, 3] - poses[:, :3, 3], axis=1)
    assert err.max() < 0.004, err
    assert r.points_board.shape == (5000, 3) and r.normals_board.dtype == np.float32
    # Everything lies in the box, above the board, and on the bunny.
    assert (np.abs(r.points_board[:, :2]) <= 0.125).all() and (r.points_board[:, 2] > 0.004).all()
    import open3d as o3d
    import open3d.core as o3c
    _, f = bunny_vertices_faces(shared_path("data", "meshes"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(v.astype(np.float32), f.astype(np.uint32))
    d = rc.compute_distance(o3c.Tensor(r.points_board)).numpy()
    assert np.median(d) < 0.002, np.median(d)


def test_circles_hold_the_turn_about_a_ball_that_depth_cannot_see():
    # A ball on a plane looks the same from every azimuth: depth-only ICP leaves the
    # camera's orbit about the ball's axis free. The circles seen with each frame fix it.
    v, f = sphere_vertices_faces((0.0, 0.0, 0.07), 0.07)
    sc = Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()
    poses = orbit(90, 0.6, 40, target=(0, 0, 0.07))[:20]   # 4 degrees a frame, 76 in all
    rng = np.random.default_rng(1)
    shots = [("geometry", k / 30, {"depth": depth_mm(render_depth(sc, T, 0.002, rng)), "ir": render_ir(sc, T)})
             for k, T in enumerate(poses)]
    s = Session(SceneSource(meta(), shots), Settings(n_points=2000, options={"geometry": {"voxel_m": 0.004}}))
    list(s.run_stage("geometry"))
    r = s.results["geometry"]
    assert r.board_found and len(r.frame_ids) == len(poses)
    err = np.linalg.norm(r.T_board_depth[:, :3, 3] - poses[:, :3, 3], axis=1)
    assert err.max() < 0.004, err


def test_a_ball_keeps_its_quarter_turn_through_a_lost_spell():
    # A hand passes in front of the sensor for 14 frames, 56 degrees of the orbit: depth
    # sees only the hand, and the circles are hidden. When they show again, the labelling
    # nearest to the last tracked pose is a quarter turn off, and a ball at the board's
    # centre fits all four turns alike: only the motion before the loss tells them apart.
    v, f = sphere_vertices_faces((0.0, 0.0, 0.07), 0.07)
    sc = Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()
    poses = orbit(90, 0.6, 40, target=(0, 0, 0.07))[:40]
    hand = {"depth": np.full((480, 640), 450, np.uint16), "ir": np.full((488, 640), 400, np.uint16)}
    rng = np.random.default_rng(2)
    shots = [("geometry", k / 30, hand if 16 <= k < 30 else
              {"depth": depth_mm(render_depth(sc, T, 0.002, rng)), "ir": render_ir(sc, T)})
             for k, T in enumerate(poses)]
    s = Session(SceneSource(meta(), shots), Settings(n_points=2000, options={"geometry": {"voxel_m": 0.004}}))
    list(s.run_stage("geometry"))
    r = s.results["geometry"]
    assert r.board_found and len(r.frame_ids) == 26, r.frame_ids
    err = np.linalg.norm(r.T_board_depth[:, :3, 3] - poses[r.frame_ids // 2, :3, 3], axis=1)
    # The first frame back starts from its circles alone (9 mm); a quarter turn off is 0.65 m.
    assert err[16] < 0.015 and np.delete(err, 16).max() < 0.004, err


def test_no_markers_keeps_camera_frame_geometry_with_a_warning():
    s, poses, _ = _session(with_ir=False, n=4)
    r = s.results["geometry"]
    assert not r.board_found
    assert any("no markers found" in w for w in s.warnings["geometry"])
    np.testing.assert_allclose(r.T_board_depth[0], np.eye(4), atol=1e-9)


def test_object_outside_the_box_is_reported():
    # Eight frames: from four, with the depth edges left out, the part outside the box is
    # a thin rim (3 % of the surface, under the warning's 5 %; 7 % from eight frames).
    s, _, _ = _session(offset=(0.0, 0.12), n=8)
    assert any("outside the box" in w for w in s.warnings["geometry"])


def test_7scenes_millimetres_read_as_disparity_are_explained(sevenscenes_dir):
    raw = cv2.imread(str(sevenscenes_dir / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    disp = {"encoding": "kinect-disparity-11",
            "disparity_to_depth": {"model": "inverse-linear", "a": -0.0030711016, "b": 3.3309495161}}
    with pytest.raises(ValueError, match="frame 0: raw depth reaches .* look like millimetres"):
        depth_metres_checked(raw, disp, "frame 0")
    d = depth_metres_checked(raw, {"encoding": "depth-mm"}, "frame 0")
    assert 0.5 < np.median(d[d > 0]) < 4


def test_disparity_declared_as_millimetres_and_wrong_scale():
    raw = np.full((48, 64), 700, np.uint16)
    raw[:10] = 2047
    with pytest.raises(ValueError, match="raw disparity declared as depth.encoding 'depth-mm'"):
        depth_metres_checked(raw, {"encoding": "depth-mm"}, "frame 3")
    with pytest.raises(ValueError, match="median depth 0.070 m is outside"):
        depth_metres_checked(np.full((48, 64), 70, np.uint16), {"encoding": "depth-mm"}, "frame 4")


def test_fusion_options_by_field_name_over_the_anchored_settings():
    from appfusion.core.geometry.fusion import ANCHORED_TRACKING, FusionParams
    from appfusion.core.geometry.fusion import fusion_params

    p = fusion_params({"voxel_m": 0.01, "depth_max_m": 4, "iterations": [3, 3]}, board_in_view=True)
    assert (p.voxel_m, p.depth_max_m, p.iterations) == (0.01, 4.0, (3, 3))
    assert p.track_scale == ANCHORED_TRACKING["track_scale"]
    assert fusion_params({}, board_in_view=False).track_scale == FusionParams.track_scale
    with pytest.raises(ValueError, match="option geometry.voxel_m='fine'"):
        fusion_params({"voxel_m": "fine"}, board_in_view=False)


@pytest.mark.parametrize("options, centred, edge_m", [({}, True, 0.02),
                                                      ({"centred_tsdf": False, "edge_jump_m": 0}, False, 0.0)])
def test_the_stage_fuses_the_exact_tsdf_without_depth_edges_unless_told_otherwise(monkeypatch, options, centred, edge_m):
    from appfusion.core.geometry import stage
    from appfusion.core.session import Progress, StageContext

    handed = []

    def tracked(src, stage_name, phases, integrate, params):
        handed.append(params)
        yield Progress("geometry", 0.0, "tracking")

    monkeypatch.setattr(stage, "track_sequence", tracked)
    src = SceneSource(meta(), [("geometry", 0.0, {"depth": np.zeros((480, 640), np.uint16)})])
    ctx = StageContext("geometry", src, Settings(options={"geometry": {"voxel_m": 0.004, **options}}), {})
    next(stage.run_geometry(ctx))
    (p,) = handed
    assert (p.centred_tsdf, p.edge_jump_m, p.voxel_m) == (centred, edge_m, 0.004)
