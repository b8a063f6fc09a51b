"""The interactive default: every stage in a worker thread, the tick only applying what it
reported (colours made off the main thread), cancels that do not wait for the sensor; and the
bpy-free colour buffers and coverage tracker behind it."""
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from appfusion.appfusion_addon import colors
from appfusion.appfusion_addon.playback import FeedSource, StreamCancelled
from appfusion.core.frames import paired_with_depth
from appfusion.core.session import Progress, Session, StageOrderError
from test_interactive_support import N, SyntheticSource, fusing_stage, geometry_stage


# ---------------------------------------------------------------- no bpy

def test_point_buffers_known_answer():
    labels = np.array([0, 2, 1, 2])
    b = colors.point_buffers({"labels": labels, "coverage": np.array([0, 5, 10, 1])}, 4, k_hint=3)
    pal = colors.cluster_palette(3)
    got = b["af_preview"].reshape(4, 4)
    assert b["af_preview"].dtype == np.float32 and b["af_preview"].shape == (16,)
    np.testing.assert_allclose(got[:, :3], pal[labels])
    np.testing.assert_allclose(got[:, 3], 1.0)
    cov = b["af_coverage"].reshape(4, 4)
    np.testing.assert_allclose(cov[0, :3], [0.9, 0.1, 0.1], atol=1e-6)       # no samples: red
    np.testing.assert_allclose(cov[1, :3], [0.1, 0.85, 0.2], atol=1e-6)      # target reached: green
    np.testing.assert_allclose(cov[2], cov[1])                               # more stays green
    hl = colors.point_buffers({"highlight": np.array([True, False, False, True])}, 4)["af_highlight"].reshape(4, 4)
    np.testing.assert_allclose(hl[:, :3], [[0.1, 0.85, 0.2], [0.9, 0.1, 0.1], [0.9, 0.1, 0.1], [0.1, 0.85, 0.2]],
                               atol=1e-6)                                    # seen green, voted red
    rho = np.array([[0.2, 0.4, 0.6]] * 4, np.float32)
    b = colors.point_buffers({"labels": labels, "rho_d": rho}, 4)
    np.testing.assert_allclose(b["af_preview"].reshape(4, 4)[:, :3], rho)    # rho_d wins over labels
    assert colors.point_buffers({"labels": labels, "coverage": np.zeros(3)}, 5) == {}   # wrong length


def test_coverage_tracker_leaves_its_colours_ready():
    from appfusion.appfusion_addon.coverage import CoverageTracker
    from appfusion.core.frames import Frame

    meta = {"depth": {"width": 64, "height": 48, "K": [[60.0, 0, 32.0], [0, 60.0, 24.0], [0, 0, 1]],
                      "encoding": "depth-mm"}}
    P = np.array([[0, 0, 1.0], [0, 0, 1.0], [5.0, 0, 1.0]], np.float32)    # two in view, one far out
    Nrm = np.array([[0, 0, -1.0]] * 3, np.float32)
    tr = CoverageTracker(P, Nrm, np.array([0, 2]), np.stack([np.eye(4)] * 2), meta, hz=1e9)
    depth = np.full((48, 64), 1000, np.uint16)
    tr(Frame(0, 0.0, "reflectance", "depth", depth))
    tr(Frame(1, 0.0, "reflectance", "ir", depth))          # not depth: ignored
    tr(Frame(2, 0.1, "reflectance", "depth", depth))
    assert tr.version == 2
    np.testing.assert_array_equal(tr.counts(), [2, 2, 0])
    assert tr.total == 4
    np.testing.assert_allclose(tr.buffer, colors.rgba(colors.coverage_colors(tr.counts())).ravel())
    first = tr.buffer
    tr(Frame(4, 0.2, "reflectance", "depth", depth))       # untracked frame: nothing registered
    assert tr.version == 2 and tr.buffer is first


def test_cancelled_stream_raises_in_a_waiting_consumer():
    feed = FeedSource(SyntheticSource(100, fps=2.0), rate=1.0)     # a pair every 0.5 s
    feed.start_phase("reflectance")
    it = feed.frames("reflectance", ("depth", "ir"))
    assert next(it).i == 0
    got = {}

    def consume():
        t0 = time.monotonic()
        try:
            for _ in it:
                pass
            got["end"] = "finished"
        except StreamCancelled:
            got["end"] = "cancelled"
        got["s"] = time.monotonic() - t0

    th = threading.Thread(target=consume)
    th.start()
    time.sleep(0.6)             # waiting for the frame after the next
    feed.end_stream()
    th.join(3.0)
    assert got["end"] == "cancelled" and got["s"] < 2.0    # not the 50 s the recording lasts


def test_stream_fps_is_the_delivery_rate():
    feed = FeedSource(SyntheticSource(16, fps=20.0), rate=1.0)
    feed.start_phase("reflectance")
    assert sum(1 for _ in paired_with_depth(feed.frames("reflectance", ("depth", "ir")))) == 16
    assert feed.stats.delivered_depth == 16 and 15.0 < feed.stats.stream_fps() < 22.0


# ---------------------------------------------------------------- the tick loop in the bpy wheel

@pytest.fixture
def runner(empty_scene):
    pytest.importorskip("bpy")
    from appfusion.appfusion_addon import runner

    yield runner
    runner.close(empty_scene)


def _session(tmp_path, feed, **impls):
    return Session(feed, workdir=tmp_path / "s.session",
                   implementations={"geometry": geometry_stage, "reflectance": fusing_stage(), **impls})


def _ticks(runner, scene, budget=0.02, limit_s=30.0, nap=0.005):
    t_end = time.perf_counter() + limit_s
    n = 0
    while runner.tick(scene, budget):
        n += 1
        assert time.perf_counter() < t_end, "the stage did not finish"
        time.sleep(nap)
    return n


def _reflectance_after_geometry(runner, scene, tmp_path, reflectance):
    """A scan whose geometry stage has run to the end, with the stand-in ``reflectance`` started
    in its worker; returns the LiveScan."""
    live = runner.attach(scene, _session(tmp_path, FeedSource(SyntheticSource(2), rate=None),
                                         reflectance=reflectance))
    runner.start_stage(scene, "geometry")
    _ticks(runner, scene)
    runner.start_stage(scene, "reflectance")
    return live


def test_every_stage_runs_in_a_worker_and_long_units_never_hold_a_tick(empty_scene, runner, tmp_path,
                                                                        monkeypatch):
    """Units of 60 ms (three budgets each) in the worker: ticks stay short, the stage finishes,
    the preview shows its labels, and the colours were made off the main thread."""
    made_on = set()
    real = colors.point_buffers

    def spy(*a, **kw):
        made_on.add(threading.current_thread() is threading.main_thread())
        return real(*a, **kw)

    from appfusion.appfusion_addon import runner as runner_mod
    monkeypatch.setattr(runner_mod, "point_buffers", spy)
    live = runner.attach(empty_scene, _session(tmp_path, FeedSource(SyntheticSource(12), rate=None),
                                               reflectance=fusing_stage(unit_s=0.06, every=2)))
    runner.start_stage(empty_scene, "geometry")
    assert live.worker is not None
    _ticks(runner, empty_scene)
    live.tick_times_s.clear()
    runner.start_stage(empty_scene, "reflectance")
    assert live.worker is not None and live.worker.is_alive()
    ticks = _ticks(runner, empty_scene)
    budget = 0.02
    assert ticks >= 10          # 12 units of 60 ms: the ticks went on meanwhile
    # Loose bound of several budgets (the last tick shows the result); no unit ever ran in a tick.
    assert max(live.tick_times_s) < 4 * budget + 0.05
    assert np.median(live.tick_times_s) < budget
    assert made_on == {False}
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "DONE"
    assert live.session.results["reflectance"].n_frames == 12
    obj = empty_scene.objects.get("AppFusionScan_preview")
    col = np.zeros(N * 4, np.float32)
    obj.data.color_attributes["af_preview"].data.foreach_get("color", col)
    assert len(np.unique(col.reshape(-1, 4)[:, :3], axis=0)) == 3
    assert len(live.preview.refresh_times) >= 2 and live.preview.appearance_times


def test_reports_between_ticks_are_merged(empty_scene, runner, tmp_path):
    """Three reports in one tick: the last fraction and message, every warning, and the labels
    of the first still shown (the later ones carry none)."""
    labels = (np.arange(N) % 3).astype(np.int32)

    def chatty(ctx):
        yield Progress("reflectance", 0.2, "one", {"labels": labels, "alpha": [0.1, 0.2, 0.3]}, ["warn a"])
        yield Progress("reflectance", 0.4, "two", {}, ["warn b"])
        yield Progress("reflectance", 0.6, "three", {"samples": 7}, ["warn a"])
        time.sleep(0.5)
        yield Progress("reflectance", 1.0, "done")
        return None

    live = _reflectance_after_geometry(runner, empty_scene, tmp_path, chatty)
    time.sleep(0.25)                        # the first three are queued, the fourth is not
    runner.take_redraw(empty_scene)
    assert runner.tick(empty_scene)
    assert runner.take_redraw(empty_scene) and not runner.take_redraw(empty_scene)   # once per change
    assert runner.tick(empty_scene) and not runner.take_redraw(empty_scene)          # nothing new
    props = empty_scene.appfusion
    row = props.stage("reflectance")
    assert row.fraction == pytest.approx(0.6) and row.message == "three"
    assert [w.text for w in props.warnings if w.stage == "reflectance"] == ["warn a", "warn b"]
    assert props.samples == 7 and [c.count for c in props.clusters] == [N // 3 + 1, N // 3 + 1, N // 3]
    col = np.zeros(N * 4, np.float32)
    empty_scene.objects["AppFusionScan_preview"].data.color_attributes["af_preview"].data.foreach_get("color", col)
    np.testing.assert_allclose(col.reshape(-1, 4)[:, :3], colors.cluster_palette(3)[labels])
    _ticks(runner, empty_scene)
    assert row.state == "SKIPPED"


def test_cancel_does_not_wait_for_the_sensor_and_resume_continues(empty_scene, runner, tmp_path):
    """Pairs 0.5 s apart: a cancel while the worker waits for one returns at once; the
    checkpoint stays and the stage resumes from it."""
    feed = FeedSource(SyntheticSource(24, fps=2.0), rate=1.0)
    live = runner.attach(empty_scene, _session(tmp_path, feed, reflectance=fusing_stage(unit_s=0.001, every=2)))
    runner.start_stage(empty_scene, "geometry")
    _ticks(runner, empty_scene)
    runner.start_stage(empty_scene, "reflectance")
    ckpt = tmp_path / "s.session" / "state" / "reflectance.checkpoint.npz"
    t_end = time.perf_counter() + 10
    while not ckpt.is_file():
        assert runner.tick(empty_scene) and time.perf_counter() < t_end
        time.sleep(0.01)
    with pytest.raises(StageOrderError, match="still running"):
        runner.start_stage(empty_scene, "reflectance")        # a second scan while one runs
    t0 = time.perf_counter()
    runner.cancel(empty_scene)
    assert time.perf_counter() - t0 < 0.35                     # the next pair was about 0.5 s away
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "CANCELLED" and live.worker is None
    assert live.session.active is None and "reflectance" not in live.session.done
    feed.rate = None
    runner.start_stage(empty_scene, "reflectance")
    _ticks(runner, empty_scene)
    res = live.session.results["reflectance"]
    assert props.stage("reflectance").state == "DONE"
    assert res.first_frame > 0 and res.n_frames == 24


def test_main_thread_stepping_keeps_to_the_budget(empty_scene, runner, tmp_path):
    """threaded=False (how the batch path steps a stage): each tick runs 5 ms units while its
    budget lasts, so no tick goes far past it, and the preview still refreshes."""
    live = runner.attach(empty_scene, _session(tmp_path, FeedSource(SyntheticSource(40), rate=None)))
    runner.start_stage(empty_scene, "geometry", threaded=False)
    _ticks(runner, empty_scene, nap=0.0)
    live.tick_times_s.clear()
    runner.start_stage(empty_scene, "reflectance", threaded=False)
    assert live.worker is None
    ticks = _ticks(runner, empty_scene, nap=0.0)
    assert ticks >= 5 and max(live.tick_times_s) < 4 * 0.02 + 0.05
    assert live.session.results["reflectance"].n_frames == 40
    assert live.preview.refresh_times


def test_a_stage_counting_its_own_coverage_stops_the_tracker(empty_scene, runner, tmp_path):
    """Once the stage's own payload carries "coverage", the tracker's registrations stop (they
    would only be overwritten), and the colours shown are the stage's."""
    cov = np.arange(N) % 4

    def counting(ctx):
        yield Progress("reflectance", 0.3, "first", {"samples": 1})
        time.sleep(0.3)
        yield Progress("reflectance", 0.6, "counted", {"coverage": cov, "samples": 2})
        time.sleep(0.3)
        yield Progress("reflectance", 1.0, "done")
        return None

    live = _reflectance_after_geometry(runner, empty_scene, tmp_path, counting)
    # The synthetic session has no registrable frames: a tracker stand-in with nothing to show.
    live.coverage = SimpleNamespace(stopped=False, version=0, buffer=None)
    time.sleep(0.15)
    runner.tick(empty_scene)
    assert not live.coverage.stopped
    time.sleep(0.3)
    runner.tick(empty_scene)
    assert live.coverage.stopped and empty_scene.appfusion.samples == 2
