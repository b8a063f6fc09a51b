"""Every stage operator through its execute path on a short virtual session (40 frames), with
the real calibrate, reflectance, albedo and finalize stages (ground-truth stand-ins for
environment and geometry until those land); then the painting round trip and a saved
.blend reopened and resumed. One module-scoped run: the stages' kernels compile once."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from appfusion.appfusion_addon.playback import FeedSource  # noqa: E402
from appfusion.core.appearance.stage import uncertain_clusters  # noqa: E402
from appfusion.core.brdf.stage import highlight_seen_leaves  # noqa: E402
from appfusion.core.recording.reader import RecordingSource  # noqa: E402
from appfusion.core.session import STAGES, Session, Settings  # noqa: E402
from test_interactive_support import groundtruth_stages  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from appfusion.core.simulate.session import simulate_recording

    return simulate_recording("three-materials", tmp_path_factory.mktemp("rec") / "v.afrec", seed=0, frames=40)


@pytest.fixture(scope="module")
def scanned(blender, recording, tmp_path_factory):
    """The scene after every stage operator ran (execute path), and the session folder."""
    from appfusion.appfusion_addon import runner

    blender.ops.wm.read_homefile(use_empty=True)
    scene = blender.context.scene
    props = scene.appfusion
    props.source, props.recording_path = "RECORDING", str(recording)
    src = RecordingSource(recording)
    workdir = tmp_path_factory.mktemp("sess") / "scan.session"
    props.n_points = len(src.groundtruth.object["vertices"])
    settings = Settings(n_points=props.n_points, texture_size=256,
                        options={"reflectance": {"res": 16}, "albedo": {"rho_s_samples": 1024}})
    runner.attach(scene, Session(FeedSource(src, rate=None), settings, workdir,
                                 implementations=groundtruth_stages(src)))
    outcome = {}
    for stage in STAGES:
        outcome[stage] = getattr(blender.ops.appfusion, f"stage_{stage}")()
    yield scene, workdir, outcome
    runner.close_all()          # the scene itself may be gone (a file was opened since)


def runner_live(scene):
    from appfusion.appfusion_addon import runner

    return runner.live_scan(scene)


def test_stage_operators_leave_the_scan_in_blender(scanned, blender):
    scene, workdir, outcome = scanned
    props = scene.appfusion
    assert all(v == {"FINISHED"} for v in outcome.values()), outcome
    states = {s: props.stage(s).state for s in STAGES}
    assert states == {"calibrate": "SKIPPED", "environment": "DONE", "geometry": "DONE", "reflectance": "DONE",
                      "albedo": "DONE", "finalize": "DONE"}
    assert any("no calibrate phase" in w.text for w in props.warnings)
    n = props.n_points
    pts = blender.data.objects["AppFusionScan_preview"]
    assert len(pts.data.vertices) == n and {"af_preview", "af_coverage", "af_highlight"} <= set(pts.data.color_attributes.keys())
    col = np.zeros(4 * n, np.float32)
    pts.data.color_attributes["af_preview"].data.foreach_get("color", col)
    # rho_d where RGB saw the point, not the grey placeholder (a 40-frame scan covers part of the object).
    rgb = col.reshape(-1, 4)[:, :3]
    seen = rgb.max(1) > 0
    assert seen.mean() > 0.1 and 0.02 < np.median(rgb[seen]) < 0.9, (seen.mean(), np.median(rgb[seen]))
    assert "AppFusionScan_surface" in blender.data.objects
    assert len(props.clusters) == props.n_clusters
    assert sum(c.count for c in props.clusters) == n
    refl = runner_live(scene).session.results["reflectance"]
    for c, a, ok in zip(props.clusters, refl.alpha, refl.fit_ok):
        assert ((c.alpha > 0.0 and c.alpha == pytest.approx(a)) if ok else c.alpha == 0.0), (c.alpha, a, ok)
    if not all(refl.fit_ok):                    # 6 IR frames in all: a cluster may lack samples
        assert any("too few samples" in w.text for w in props.warnings)
    assert any(max(c.rho_s) > 0 for c in props.clusters)
    # green where the IR saw the point's own highlight, red where its cluster was voted
    pts.data.color_attributes["af_highlight"].data.foreach_get("color", col)
    green = col.reshape(-1, 4)[:, 1] > 0.5
    np.testing.assert_array_equal(green, highlight_seen_leaves(refl.leaf_sums, refl.w_min)[refl.leaf_of_point])
    # each row carries rho_s's standard error, and the uncertain ones are the stage's warnings
    alb = runner_live(scene).session.results["albedo"]
    for c, sig in zip(props.clusters, alb.rho_s_sigma):
        assert c.rho_s_sigma == pytest.approx(float(sig.max())) and c.rho_s_sigma > 0
    flagged = [k for k, c in enumerate(props.clusters) if c.rho_s_uncertain]
    assert flagged == np.flatnonzero(uncertain_clusters(alb.rho_s, alb.rho_s_sigma)).tolist()
    assert flagged == [k for k in range(len(props.clusters))
                       if any(w.text.startswith(f"albedo: cluster {k}: rho_s") for w in props.warnings)]
    assert "AppFusionScan" in blender.data.objects and "AppFusionScan_material" in blender.data.materials
    assert (workdir / "asset" / "mesh.obj").is_file()
    assert props.session_dir == str(workdir)


def test_painting_round_trip_moves_points_and_refits_alpha(scanned, blender):
    from appfusion.appfusion_addon import painting, runner

    scene, workdir, _ = scanned
    live = runner.live_scan(scene)
    before = live.session.results["reflectance"]
    assert blender.ops.appfusion.paint_clusters() == {"FINISHED"}
    obj = blender.data.objects["AppFusionScan_paint"]
    attr = obj.data.color_attributes[painting.PAINT_ATTR]
    k = len(before.alpha)
    # "paint" every vertex of the cluster with the most points in the stage's pool (those
    # whose IR samples its alpha was fitted on) into the smallest other cluster
    v_labels = painting.read_labels(obj, k)
    pooled = np.bincount(before.labels, weights=before.leaf_pool[before.leaf_of_point], minlength=k)
    src_c = int(np.argmax(pooled))
    counts = np.bincount(v_labels, minlength=k).astype(float)
    counts[src_c] = np.inf
    dst_c = int(np.argmin(counts))
    col = np.zeros(4 * len(obj.data.vertices), np.float32)
    attr.data.foreach_get("color", col)
    col = col.reshape(-1, 4)
    col[v_labels == src_c, :3] = painting.paint_palette(k)[dst_c]
    attr.data.foreach_set("color", col.ravel())
    assert blender.ops.appfusion.apply_painted_clusters(refinalize=False) == {"FINISHED"}
    after = live.session.results["reflectance"]
    moved = np.asarray(after.labels) != np.asarray(before.labels)
    assert moved.sum() > 0.5 * (np.asarray(before.labels) == src_c).sum()
    assert np.all(np.asarray(after.labels)[moved] == dst_c)
    assert not np.isclose(after.alpha[dst_c], before.alpha[dst_c])        # refitted
    assert scene.appfusion.clusters[dst_c].count == int((np.asarray(after.labels) == dst_c).sum())
    saved = np.load(workdir / "state" / "reflectance.npz")["labels"]
    assert np.array_equal(saved, after.labels)                          # the session folder has it
    assert not scene.appfusion.painting


def test_painting_starts_from_the_albedo_stage_s_labels_and_then_owns_them(scanned):
    import dataclasses

    from appfusion.appfusion_addon import painting, runner
    from appfusion.core.appearance.rgb_labels import labels_in_use

    scene, _, _ = scanned
    res = runner.live_scan(scene).session.results
    refl, alb = res["reflectance"], res["albedo"]
    k = len(refl.alpha)
    rgb = np.asarray(refl.labels, np.int32).copy()
    rgb[:20] = (rgb[:20] + 1) % k                       # what an rgb_labels pass moved
    alb_rgb = dataclasses.replace(alb, labels=rgb)
    painted = rgb.copy()
    painted[20:30] = (painted[20:30] + 1) % k            # the user paints ten more points
    out, new_alb, n = painting.refit(refl, alb_rgb, painted)
    assert n == 10                                       # counted against the labels in use
    assert np.array_equal(out.labels, painted)           # the relabelled points moved too
    assert len(new_alb.labels) == 0 and np.array_equal(labels_in_use(out, new_alb), painted)


def test_saved_blend_reopens_and_resumes(scanned, blender, tmp_path, recording):
    from appfusion.appfusion_addon import runner

    scene, workdir, _ = scanned
    blend = tmp_path / "scan.blend"
    blender.ops.wm.save_as_mainfile(filepath=str(blend))
    blender.ops.wm.open_mainfile(filepath=str(blend))       # load_post closes the live sessions
    scene = blender.context.scene
    props = scene.appfusion
    assert runner.live_scan(scene) is None
    assert props.session_dir == str(workdir) and props.recording_path == str(recording)
    assert props.stage("albedo").state == "DONE" and props.stage("calibrate").state == "SKIPPED"
    live = runner.get_or_open(scene)                          # reopened from the session folder
    assert set(live.session.done) == set(STAGES)
    assert len(live.session.results["reflectance"].labels) == props.n_points
    runner.close(scene)
