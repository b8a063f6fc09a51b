"""The per-tick logic of the modal operators, driven directly (timers never fire headless)."""
import time

import numpy as np
import pytest

pytest.importorskip("bpy")

from appfusion.appfusion_addon.playback import FeedSource  # noqa: E402
from appfusion.core.session import Session, StageOrderError  # noqa: E402
from test_interactive_support import (N, SyntheticSource, finalize_stage, fusing_stage,  # noqa: E402
                                      geometry_stage)


def _session(tmp_path, feed, **impls):
    return Session(feed, workdir=tmp_path / "s.session",
                   implementations={"geometry": geometry_stage, "reflectance": fusing_stage(), **impls})


@pytest.fixture
def runner(empty_scene):
    from appfusion.appfusion_addon import runner

    yield runner
    runner.close(empty_scene)


def _run(runner, scene, stage, budget=0.02, limit_s=30.0):
    runner.start_stage(scene, stage)
    t_end = time.perf_counter() + limit_s
    ticks = 0
    while runner.tick(scene, budget):
        ticks += 1
        assert time.perf_counter() < t_end, f"{stage} did not finish"
        time.sleep(0.002)       # between timer events the worker has the interpreter to itself
    return ticks


def test_tick_advances_within_budget_and_writes_preview(empty_scene, runner, tmp_path):
    live = runner.attach(empty_scene, _session(tmp_path, FeedSource(SyntheticSource(40), rate=None)))
    _run(runner, empty_scene, "geometry")
    assert empty_scene.appfusion.stage("geometry").state == "DONE"
    live.tick_times_s.clear()
    budget = 0.02
    ticks = _run(runner, empty_scene, "reflectance", budget)
    assert ticks >= 5, "40 pairs of 5 ms must take several 20 ms ticks"
    # One unit may overrun the budget; several budgets is the bound (not a benchmark).
    assert max(live.tick_times_s) < 4 * budget + 0.05
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "DONE"
    assert live.session.results["reflectance"].n_frames == 40
    assert len(props.clusters) == 3 and props.clusters[1].alpha == pytest.approx(0.2)
    assert sum(c.count for c in props.clusters) == N
    obj = empty_scene.objects.get("AppFusionScan_preview")
    assert obj is not None and len(obj.data.vertices) == N
    col = np.zeros(N * 4, np.float32)
    obj.data.color_attributes["af_coverage"].data.foreach_get("color", col)
    assert np.allclose(col.reshape(-1, 4)[:, 1], 0.85)  # every point reached the coverage target
    obj.data.color_attributes["af_preview"].data.foreach_get("color", col)
    assert len(np.unique(col.reshape(-1, 4)[:, :3], axis=0)) == 3   # one colour per cluster
    assert obj.modifiers[0].node_group is not None                  # drawn as points
    assert empty_scene.objects.get("AppFusionScan_camera") is not None
    assert empty_scene.objects.get("AppFusionScan_surface") is not None   # fused surface after geometry


def test_ticks_never_wait_for_the_sensor(empty_scene, runner, tmp_path):
    """Frames 0.1 s apart, played at their recorded rate: ticks with no frame return at once,
    the stage still gets every frame, and the feed's fps follows the recording."""
    feed = FeedSource(SyntheticSource(12, fps=10.0), rate=1.0)
    live = runner.attach(empty_scene, _session(tmp_path, feed))
    _run(runner, empty_scene, "geometry")
    live.tick_times_s.clear()
    t0 = time.perf_counter()
    ticks = _run(runner, empty_scene, "reflectance", 0.02)
    wall = time.perf_counter() - t0
    assert 1.0 < wall < 3.0               # 12 pairs at 10 fps: about 1.1 s of recording
    assert ticks > 20                     # many idle ticks, none of them blocking
    assert np.median(live.tick_times_s) < 0.005
    assert max(live.tick_times_s) < 0.02 * 4 + 0.05
    assert live.session.results["reflectance"].n_frames == 12 and feed.stats.dropped == 0


def test_preview_refresh_rate(empty_scene, runner, tmp_path):
    """A 30 fps stream over about 1.3 s: the points refresh at >= 5 Hz while the stage runs."""
    feed = FeedSource(SyntheticSource(40, fps=30.0), rate=1.0)
    live = runner.attach(empty_scene, _session(tmp_path, feed, reflectance=fusing_stage(every=2)))
    _run(runner, empty_scene, "geometry")
    live.preview.refresh_times.clear()
    t0 = time.perf_counter()
    _run(runner, empty_scene, "reflectance")
    wall = time.perf_counter() - t0
    assert len(live.preview.refresh_times) / wall >= 5.0


def test_cancel_keeps_checkpoint_and_resume_continues(empty_scene, runner, tmp_path):
    feed = FeedSource(SyntheticSource(40), rate=None)
    live = runner.attach(empty_scene, _session(tmp_path, feed))
    _run(runner, empty_scene, "geometry")
    runner.start_stage(empty_scene, "reflectance")
    while not (tmp_path / "s.session" / "state" / "reflectance.checkpoint.npz").is_file():
        assert runner.tick(empty_scene, 0.01)
    runner.cancel(empty_scene)
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "CANCELLED" and props.active_stage == ""
    assert live.session.active is None and not feed.streaming
    ck_next = live.session.results.get("reflectance")
    assert ck_next is None
    _run(runner, empty_scene, "reflectance")
    res = live.session.results["reflectance"]
    assert res.first_frame > 0            # resumed from the checkpoint, not from frame 0
    assert res.n_frames == 40             # and every pair fused exactly once in all


def test_second_scan_and_out_of_order_are_refused(empty_scene, runner, tmp_path, blender):
    feed = FeedSource(SyntheticSource(40), rate=None)
    runner.attach(empty_scene, _session(tmp_path, feed))
    with pytest.raises(StageOrderError, match="needs geometry"):
        runner.start_stage(empty_scene, "reflectance")
    runner.start_stage(empty_scene, "geometry", threaded=False)    # stays running until ticked
    with pytest.raises(StageOrderError, match="still running"):
        runner.start_stage(empty_scene, "reflectance")
    other = blender.data.scenes.new("Other")
    try:
        runner.attach(other, _session(tmp_path / "o", FeedSource(SyntheticSource(4), rate=None)))
        with pytest.raises(StageOrderError, match="already running in scene"):
            runner.start_stage(other, "geometry")
    finally:
        runner.close(other)
        blender.data.scenes.remove(other)


def test_finalize_runs_in_a_worker_thread(empty_scene, runner, tmp_path, monkeypatch):
    from appfusion.appfusion_addon import results

    applied = []
    monkeypatch.setattr(results, "_finalize", lambda scene, live, asset: applied.append(asset))
    live = runner.attach(empty_scene, _session(tmp_path, FeedSource(SyntheticSource(4), rate=None),
                                               finalize=finalize_stage))
    _run(runner, empty_scene, "geometry")
    live.tick_times_s.clear()
    runner.start_stage(empty_scene, "finalize")
    assert live.worker is not None and live.worker.is_alive()
    while runner.tick(empty_scene, 0.02):
        time.sleep(0.005)
    assert max(live.tick_times_s) < 0.01          # the main thread only applies reports
    assert empty_scene.appfusion.stage("finalize").state == "DONE"
    assert len(applied) == 1 and applied[0].n_points == N


def test_stage_error_ends_with_message_and_stays_resumable(empty_scene, runner, tmp_path):
    def broken(ctx):
        yield from fusing_stage()(ctx)
        raise OSError("disk full")

    live = runner.attach(empty_scene, _session(tmp_path, FeedSource(SyntheticSource(8), rate=None),
                                               reflectance=broken))
    _run(runner, empty_scene, "geometry")
    _run(runner, empty_scene, "reflectance")
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "FAILED"
    assert "disk full" in runner.last_error(empty_scene) and "disk full" in props.warnings[-1].text
    assert live.session.can_start("reflectance") == (True, "")
