"""The per-tick logic of the modal operators, driven directly (timers never fire headless)."""
import time
from dataclasses import dataclass

import numpy as np
import pytest

pytest.importorskip("bpy")

from appfusion.core.session import Progress, Session  # noqa: E402

N = 500


@dataclass
class FakeGeometry:
    points_board: np.ndarray


@dataclass
class FakeReflectance:
    labels: np.ndarray


class NoFrames:
    meta: dict = {}

    def frames(self, phase=None, streams=None, start=0):
        return iter(())


def geometry_stage(ctx):
    yield Progress("geometry", 1.0, "points ready", {"T_board_depth": np.eye(4)})
    return FakeGeometry(np.random.default_rng(0).normal(size=(N, 3)).astype(np.float32) * 0.05)


def slow_reflectance(ctx):
    """Each unit takes ~5 ms, like one fused IR frame."""
    labels = np.zeros(N, np.int32)
    for k in range(40):
        time.sleep(0.005)
        labels[: (k + 1) * N // 40] = k % 3
        yield Progress("reflectance", (k + 1) / 40, f"frame {k}",
                       {"labels": labels.copy(), "coverage": np.full(N, k), "alpha": [0.05, 0.2, 0.5],
                        "cluster_counts": [N // 3] * 3, "fps": 30.0, "samples": k * 1000})
    return FakeReflectance(labels)


@pytest.fixture
def live(empty_scene, tmp_path):
    from appfusion.appfusion_addon import runner

    sess = Session(NoFrames(), workdir=tmp_path,
                   implementations={"geometry": geometry_stage, "reflectance": slow_reflectance})
    live = runner.attach(empty_scene, sess)
    yield live
    runner.close(empty_scene)


def test_tick_advances_within_budget_and_writes_preview(empty_scene, live):
    from appfusion.appfusion_addon import runner

    runner.start_stage(empty_scene, "geometry")
    while runner.tick(empty_scene, 0.02):
        pass
    assert empty_scene.appfusion.stage("geometry").state == "DONE"
    runner.start_stage(empty_scene, "reflectance")
    budget = 0.02
    ticks = 0
    while runner.tick(empty_scene, budget):
        ticks += 1
    assert ticks >= 5, "a 200 ms stage must take several 20 ms ticks"
    # One unit may overrun the budget; several budgets is the bound (not a benchmark).
    assert max(live.tick_times_s) < 4 * budget + 0.05
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "DONE"
    assert len(props.clusters) == 3 and props.clusters[1].alpha == pytest.approx(0.2)
    obj = empty_scene.objects.get("AppFusionScan_preview")
    assert obj is not None and len(obj.data.vertices) == N
    col = np.zeros(N * 4, np.float32)
    obj.data.color_attributes["af_coverage"].data.foreach_get("color", col)
    assert np.allclose(col.reshape(-1, 4)[:, 1], 0.85)  # every point reached the coverage target
    assert empty_scene.objects.get("AppFusionScan_camera") is not None


def test_cancel_keeps_state_and_refuses_second_start(empty_scene, live):
    from appfusion.appfusion_addon import runner
    from appfusion.core.session import StageOrderError

    runner.start_stage(empty_scene, "geometry")
    with pytest.raises(StageOrderError, match="still running"):
        runner.start_stage(empty_scene, "reflectance")
    runner.cancel(empty_scene)
    assert empty_scene.appfusion.stage("geometry").state == "CANCELLED"
    runner.start_stage(empty_scene, "geometry")
    while runner.tick(empty_scene, 0.02):
        pass
    assert "geometry" in live.session.done
