"""report.json's accuracy figures: known answers for the environment, ball and board-frame errors."""
from __future__ import annotations

import types

import numpy as np

from appfusion.core import report
from appfusion.core.lighting.stage import EnvironmentResult
from appfusion.core.simulate import environment as envmod
from appfusion.core.sphere_map import equirect_to_squares


def _env_result(squares: np.ndarray, center=(0.0, 0.0, 0.05), radius=0.05) -> EnvironmentResult:
    return EnvironmentResult(squares, np.zeros((4, 8, 3), np.float32), np.ones(squares.shape[:3], np.float32),
                             np.asarray(center, np.float64), radius, 0.0005, 10)


def test_environment_and_ball_figures_against_the_truth():
    truth = envmod.office(64)
    gt = types.SimpleNamespace(environment=truth, ball={"center_board_m": [0.0, 0.0, 0.05], "radius_m": 0.05})
    sq = equirect_to_squares(truth, 32)
    same = report.environment_figures(_env_result(2.0 * sq), gt, np.eye(4))   # any global scale is free
    assert same["environment_rel_rmse"] < 0.15 and same["ball_center_err_m"] == 0.0
    # A map rotated a quarter turn about z is wrong, unless the board's own quarter turn says so.
    Rz = np.eye(4)
    Rz[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    turned = equirect_to_squares(np.roll(truth, truth.shape[1] // 4, axis=1), 32)
    wrong = report.environment_figures(_env_result(turned), gt, np.eye(4))["environment_rel_rmse"]
    assert wrong > 3 * same["environment_rel_rmse"]
    off = report.environment_figures(_env_result(sq, center=(0.003, 0.0, 0.054), radius=0.0505), gt, np.eye(4))
    np.testing.assert_allclose([off["ball_center_err_m"], off["ball_radius_rel_err"]], [0.005, 0.01], rtol=1e-9)


def test_board_frame_error_is_the_rigid_move_between_the_paths():
    rng = np.random.default_rng(0)
    T_gt = np.tile(np.eye(4), (30, 1, 1))
    T_gt[:, :3, 3] = rng.normal(size=(30, 3)) * 0.3
    a = np.radians(1.0)
    M = np.eye(4)
    M[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    M[:3, 3] = [0.001, 0.0, 0.002]
    geo = types.SimpleNamespace(frame_ids=np.arange(30), T_board_depth=M @ T_gt, board_found=True)
    gt = types.SimpleNamespace(poses={i: T_gt[i] for i in range(30)}, object=None, environment=None, ball=None)
    fig = report.accuracy_figures({"geometry": geo}, gt, {})
    assert abs(fig["board_frame_err_deg"] - 1.0) < 1e-6
    assert abs(fig["board_frame_err_m"] - np.linalg.norm(np.linalg.inv(M)[:3, 3])) < 1e-9


def test_truth_at_the_points_is_read_as_the_simulator_renders_it():
    # Two triangles of a unit square; albedo 0 at x = 0 and 1 at x = 1 (a ramp, as rendered).
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    rho = np.array([[0.0], [1.0], [1.0], [0.0]])
    label = np.array([0, 1, 1, 0])
    pts = np.array([[0.3, 0.1, 0.02], [0.7, 0.9, -0.01], [0.45, 0.5, 0.0]])
    np.testing.assert_allclose(report.surface_values(pts, V, F, rho, blend=True)[:, 0], [0.3, 0.7, 0.45], atol=1e-6)
    # Labels come from the nearest corner of the triangle under the point, never blended.
    np.testing.assert_array_equal(report.surface_values(pts, V, F, label, blend=False), [0, 1, 0])


def test_near_highlight_labels_use_the_all_points_matching():
    from appfusion.core.brdf import hbsab
    res = 8
    sums = np.zeros((2, res * res, hbsab.NCH), np.float32)
    centre = int(np.argmin(((hbsab.entry_centres(res) - 0.5) ** 2).sum(1)))
    sums[0, centre, hbsab.W] = 10.0      # leaf 0 saw its highlight's core, leaf 1 nothing
    truth = np.array([0, 0, 1, 1, 1, 0])
    refl = types.SimpleNamespace(leaf_sums=sums, leaf_of_point=np.array([0, 0, 0, 1, 1, 1]),
                                 labels=np.array([1, 1, 1, 0, 0, 0]), alpha=np.array([0.1, 0.3]), w_min=2.0)
    fig = report._near_highlight_labels(refl, refl.labels, truth, {0: 1, 1: 0})
    assert fig["near_highlight_share"] == 0.5
    assert abs(fig["label_accuracy_near_highlight"] - 2 / 3) < 1e-12   # points 0, 1 right, 2 wrong
    assert "label_accuracy_spread" not in fig
    # With the points: leaf 0 right, leaf 1 takes leaf 0's majority (0): only point 5 of it right.
    pts = np.c_[np.arange(6.0), np.zeros(6), np.zeros(6)]
    spread = report._near_highlight_labels(refl, refl.labels, truth, {0: 1, 1: 0}, pts)["label_accuracy_spread"]
    assert abs(spread - 4 / 6) < 1e-12
    assert report._near_highlight_labels(types.SimpleNamespace(leaf_sums=np.zeros(0), leaf_of_point=np.zeros(0)),
                                         np.zeros(0), truth, {}) == {}


def test_ir_calibration_figures_against_the_virtual_sensor(tmp_path):
    import json

    from appfusion.core.calib.stage import IrCalibrationResult
    from appfusion.core.recording.reader import GroundTruth

    rng = np.random.default_rng(0)
    pattern = (rng.gamma(1.6, 2.8, (72, 96)) + 3.4) / 57.7          # the simulator's cells
    (tmp_path / "sensor.json").write_text(json.dumps({"ir": {"response_gamma": 0.9, "background": 8.0,
                                                            "pattern_f_px": 58.0}}))
    np.savez(tmp_path / "emitter.npz", gain=pattern.astype(np.float32))
    crop = pattern[6:66, 8:88]                                       # a centred 60 x 80 map of the same cells
    gain = crop / crop[5:].mean() * (1 + 0.02 * rng.choice([-1, 1], crop.shape))
    n = np.full(crop.shape, 30, np.int32)
    n[:5] = 0                                                        # unmeasured rows do not count
    gain[:5] = 9.0
    cal = IrCalibrationResult(0.92, 1.6, 2.8, 700.0, 7.4, 1.0, 20, np.array([0.5, 0.9]),
                              emitter_gain=gain.astype(np.float32), emitter_gain_samples=n, emitter_gain_f_px=58.0)
    f = report.ir_calibration_figures(cal, GroundTruth(tmp_path))
    assert abs(f["ir_gamma_err"] - 0.02) < 1e-9 and abs(f["ir_background_err"] - 0.6) < 1e-9
    assert abs(f["emitter_gain_rel_err"] - 0.02) < 1e-6
    other_pitch = IrCalibrationResult(**{**cal.__dict__, "emitter_gain_f_px": 580.0})
    assert "emitter_gain_rel_err" not in report.ir_calibration_figures(other_pitch, GroundTruth(tmp_path))
    assert report.ir_calibration_figures(None, GroundTruth(tmp_path)) == {}
