"""Render PSNR at novel views and lighting, the whole pipeline (issue 8's acceptance).

A short virtual session (three-materials, 120 frames: the first quarter of every sweep)
goes through every estimated stage and the batch writer; its scene.blend is rendered in
Cycles at 3 views off the sweeps' elevations, under a lighting no session uses, against
the true object with its true materials (``appfusion_addon/writers/novel_views.py``).
The figure the code reaches is pinned, so a regression in any stage shows here. The full
480-frame sessions' figures are in docs/accuracy.md.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from appfusion.appfusion_addon.writers import novel_views as nv  # noqa: E402

# Measured 2026-12-20 (22.61 / 28.17 / 20.01 dB, was 22.56 / 26.34 / 20.15 before the mesh carried the
# points' normals): 120 frames, 20k points, 256^2 maps, 128^2 px at 32 spp. (24.91 / 25.99 / 19.93 before
# session 3's environment and label changes; the full sessions' figures are in docs/accuracy.md.)
# Re-pinned 2026-12-21 at 23.17 / 23.55 / 19.01 dB (was 22.51 / 28.16 / 20.09 at c24853c on the same
# recording), after clipped IR samples became censored samples of the Ward fit: this short session's
# labels are 0.62 right before and after, and its glossy cluster's alpha went 0.058 -> 0.038 (true 0.05),
# which costs the second view 4.6 dB. The full sessions gained (docs/accuracy.md, 2026-12-21); eq. 8's
# rho_s instead of the within-point one gives 22.49 / 23.66 / 20.14 here.
PINNED_VIEWS_DB = (23.1, 23.5, 19.0)
MARGIN_DB = 2.0


# ----------------------------------------------------------------- known answers, no pipeline

def test_equirect_directions_follow_blenders_environment_texture():
    d = nv.equirect_directions(8)
    assert d.shape == (8, 16, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    assert d[0, :, 2].min() > 0.9 and d[-1, :, 2].max() < -0.9   # row 0 is the top
    mid = d[3:5].mean(0)                                          # near the horizon
    assert mid[8, 0] > 0.9 and mid[4, 1] > 0.9 and mid[12, 1] < -0.9   # u = 0.5: +x, 0.25: +y, 0.75: -y


def test_novel_environment_is_fixed_by_its_seed_and_differs_between_seeds():
    a, b, c = nv.novel_environment(11, 32), nv.novel_environment(11, 32), nv.novel_environment(12, 32)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert a.dtype == np.float32 and a.min() > 0.0
    assert a[:16].mean() > 2 * a[16:].mean()   # a sky above, a ground below


def test_compare_views_counts_missing_geometry_as_error():
    rng = np.random.default_rng(0)
    truth = np.zeros((20, 20, 4), np.float32)
    truth[5:15, 5:15, :3] = rng.uniform(0.2, 0.8, (10, 10, 3))
    truth[5:15, 5:15, 3] = 1.0
    same, half = truth.copy(), truth.copy()
    half[5:10, 5:15] = 0.0
    scores, counts, peaks = nv.compare_views([same, half], [truth, truth])
    assert scores[0] == float("inf") and np.isfinite(scores[1]) and scores[1] < 15.0
    assert counts == [100, 100] and peaks[0] == pytest.approx(truth[..., :3].max())
    with pytest.raises(ValueError, match="novel view 0"):
        nv.compare_views([same], [np.zeros_like(truth)])


def test_board_quarter_turn_recovered_from_the_poses(tmp_path):
    rng = np.random.default_rng(1)
    Rz = np.eye(4)
    Rz[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]   # the truth's frame is the estimate's turned by +90 degrees
    gt, est = tmp_path / "gt", tmp_path / "asset"
    gt.mkdir(), est.mkdir()
    rows_gt, rows_est = [], []
    for i in range(6):
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-0.5, 0.5, 3) + [0.0, 0.0, 0.6]
        rows_gt.append({"i": i, "T_board_depth": T.tolist()})
        rows_est.append({"i": i, "T_board_depth": (Rz.T @ T).tolist()})
    (gt / "poses.jsonl").write_text("\n".join(json.dumps(r) for r in rows_gt))
    (est / "poses.jsonl").write_text("\n".join(json.dumps(r) for r in rows_est))
    S, turns = nv.board_quarter_turn(est, gt)
    assert turns == 1
    np.testing.assert_allclose(S, Rz, atol=1e-12)
    assert nv.board_quarter_turn(tmp_path / "none", gt)[1] == 0


def test_the_novel_world_lights_from_where_the_map_says(tmp_path):
    """The in-memory World shows each texel from the direction equirect_directions names:
    light only from the upper +y quarter of the sphere lights a white plane's +y and top
    faces, never its -y and bottom faces (a wrong azimuth sign or row order swaps them)."""
    d = nv.equirect_directions(32)
    env = (((d[..., 1] > 0) & (d[..., 2] > 0))[..., None] * np.ones(3)).astype(np.float32)

    def plane(rotation):
        return lambda: bpy.ops.mesh.primitive_plane_add(size=2.0, rotation=rotation)

    lit = {}
    for name, rotation, views in (("vertical", (np.pi / 2, 0.0, 0.0), [(90.0, 0.0), (-90.0, 0.0)]),
                                  ("horizontal", (0.0, 0.0, 0.0), [(0.0, 89.0), (0.0, -89.0)])):
        imgs = nv.render_views(plane(rotation), env, np.zeros(3), 0.1, views, (8, 8), 4, tmp_path, name)
        lit[name] = [float(img[..., :3].mean()) for img in imgs]
    for name, (front, back) in lit.items():
        assert front > 0.2 and back < 0.02, (name, front, back)


# ----------------------------------------------------------------- the whole pipeline

@pytest.fixture(scope="module")
def scanned(tmp_path_factory):
    from appfusion.appfusion_addon import batch
    from appfusion.core.recording.reader import RecordingSource
    from appfusion.core.session import Settings
    from appfusion.core.simulate.session import simulate_recording

    root = tmp_path_factory.mktemp("render-psnr")
    rec = simulate_recording("three-materials", root / "s.afrec", seed=0, frames=120)
    src = RecordingSource(rec)
    settings = Settings(n_points=20_000, n_clusters=3, texture_size=256, seed=0).validate()
    report = batch.scan(str(rec), root / "asset", settings=settings, force=True, render=False,
                        log=lambda m: None, source=src)
    return root / "asset", src.groundtruth.folder, report


@pytest.mark.slow
def test_scan_renders_like_the_true_object_at_novel_views(scanned):
    asset, gt, report = scanned
    assert report["ok"] and not report["missing_stages"]
    t0 = time.perf_counter()
    score = nv.render_psnr(asset, gt, size=(128, 128), samples=32)
    print(f"render PSNR per view (dB): {[f'{s:.2f}' for s in score.psnr_db]}, mean {score.mean_db:.2f}, "
          f"mask {score.mask_px} px, {time.perf_counter() - t0:.1f} s")
    assert score.quarter_turns == 0
    assert min(score.mask_px) > 0.3 * 128 * 128
    assert all(np.isfinite(score.psnr_db))
    for got, pinned in zip(score.psnr_db, PINNED_VIEWS_DB):
        assert got >= pinned - MARGIN_DB
    assert score.mean_db >= float(np.mean(PINNED_VIEWS_DB)) - MARGIN_DB
    figs = score.figures()
    assert set(figs) == {"render_psnr_db", "render_psnr_views_db", "render_mask_px"}
