"""The add-on inside the bpy wheel: registration, properties, panel drawing, operators."""
import numpy as np
import pytest

pytest.importorskip("bpy")


def _our_classes(bpy):
    from appfusion.appfusion_addon import registration

    return registration.CLASSES


def test_register_unregister_leaves_nothing(blender):
    import addon_utils

    bpy = blender
    classes = _our_classes(bpy)
    assert hasattr(bpy.types.Scene, "appfusion")
    assert all(getattr(c, "is_registered", False) for c in classes)
    addon_utils.disable("appfusion", default_set=True, handle_error=None)
    try:
        assert not hasattr(bpy.types.Scene, "appfusion")
        assert not any(getattr(c, "is_registered", False) for c in classes)
        assert not hasattr(bpy.ops.appfusion, "run_stage") or "run_stage" not in dir(bpy.ops.appfusion)
    finally:
        addon_utils.enable("appfusion", default_set=True, handle_error=None)
    assert hasattr(bpy.types.Scene, "appfusion")


def test_settings_defaults_and_stage_rows(empty_scene):
    props = empty_scene.appfusion
    assert props.source == "VIRTUAL" and props.n_points == 100_000 and props.integrator == "fast"
    assert props.stage("albedo").name == "albedo" and len(props.stages) == 6


def test_the_ir_calibration_recording_reaches_the_calibrate_stage(empty_scene):
    from pathlib import Path

    from appfusion.appfusion_addon.runner import settings_from_props

    props = empty_scene.appfusion
    assert settings_from_props(props).options == {}
    props.ir_calibration_path = "~/sheet.afrec"
    assert settings_from_props(props).option("calibrate", "recording", None) == str(Path("~/sheet.afrec").expanduser())


def test_preferences_registered(blender):
    from appfusion.appfusion_addon import preferences

    prefs = preferences.get(blender.context)
    assert prefs is not None and prefs.device_index == 0


def test_wrong_blender_version_is_refused_clearly():
    from appfusion.appfusion_addon.version_check import check_blender_version

    check_blender_version((5, 0, 1))
    with pytest.raises(RuntimeError, match="needs Blender 5.0.x.*this is Blender 4.2.0"):
        check_blender_version((4, 2, 0))
    with pytest.raises(RuntimeError, match="5.1.0"):
        check_blender_version((5, 1, 0))


class _Layout:
    """Stands in for UILayout so draw() can run headless; records what it was asked to draw."""

    def __init__(self, log):
        self.log = log

    def __getattr__(self, name):
        def call(*args, **kw):
            self.log.append((name, args, kw))
            return self if name in ("box", "column", "row", "split") else _Op()
        return call


class _Op:
    stage = ""
    refinalize = True


@pytest.mark.parametrize("source", ["VIRTUAL", "RECORDING", "DEVICE"])
@pytest.mark.parametrize("state", ["PENDING", "RUNNING", "DONE", "CANCELLED", "FAILED", "SKIPPED"])
def test_panel_draws_in_every_state(empty_scene, blender, state, source):
    from appfusion.core.session import STAGES
    from appfusion.panels.main import VIEW3D_PT_appfusion

    props = empty_scene.appfusion
    props.source = source
    props.stage("geometry").state = state
    props.stage("geometry").fraction = 0.4
    props.active_stage = "geometry" if state == "RUNNING" else ""
    props.painting = state == "DONE"
    props.fps, props.samples, props.frames_dropped = (29.5, 1200, 3) if state == "RUNNING" else (0, 0, 0)
    c = props.clusters.add()
    c.alpha, c.count = 0.2, 10
    if state == "FAILED":
        w = props.warnings.add()
        w.stage, w.text = "geometry", "markers not seen"
    log = []
    panel = type("P", (), {"layout": _Layout(log)})()
    VIEW3D_PT_appfusion.draw(panel, blender.context)
    ops = [a[0] for n, a, _ in log if n == "operator"]
    assert [f"appfusion.stage_{s}" for s in STAGES] == ops[:6] and "appfusion.scan_all" in ops
    assert ("appfusion.cancel_stage" in ops) == (state == "RUNNING")
    assert ("appfusion.apply_painted_clusters" in ops) == (state == "DONE")
    names = [n for n, _, _ in log]
    assert ("progress" in names) == (state in {"RUNNING", "DONE", "CANCELLED", "FAILED"})
    labels = [kw.get("text", "") for n, _, kw in log if n == "label"]
    assert ("markers not seen" in labels) == (state == "FAILED")
    props_drawn = [a[1] for n, a, _ in log if n == "prop"]
    assert {"n_clusters", "n_points", "integrator", "texture_size"} <= set(props_drawn)
    if source == "DEVICE":
        assert {"tilt_deg", "led"} <= set(props_drawn)


def test_check_dependencies_operator(blender):
    assert blender.ops.appfusion.check_dependencies() == {"FINISHED"}


def test_stage_out_of_order_is_refused(empty_scene, blender, tmp_path):
    props = empty_scene.appfusion
    props.output_dir = str(tmp_path)
    with pytest.raises(RuntimeError, match="needs geometry"):
        blender.ops.appfusion.run_stage(stage="albedo")


def test_cancel_and_finish_operators(empty_scene, blender, tmp_path):
    from appfusion.appfusion_addon import runner
    from appfusion.appfusion_addon.playback import FeedSource
    from appfusion.core.session import Session
    from test_interactive_support import SyntheticSource, fusing_stage, geometry_stage

    sess = Session(FeedSource(SyntheticSource(40, fps=10.0), rate=1.0), workdir=tmp_path / "s",
                   implementations={"geometry": geometry_stage, "reflectance": fusing_stage()})
    live = runner.attach(empty_scene, sess)
    try:
        assert blender.ops.appfusion.stage_geometry() == {"FINISHED"}
        runner.start_stage(empty_scene, "reflectance")
        assert blender.ops.appfusion.cancel_stage() == {"FINISHED"}
        assert empty_scene.appfusion.stage("reflectance").state == "CANCELLED"
        runner.start_stage(empty_scene, "reflectance")
        runner.tick(empty_scene)
        assert blender.ops.appfusion.finish_capture() == {"FINISHED"}   # 4 s of recording cut short
        while runner.tick(empty_scene):
            pass
        assert empty_scene.appfusion.stage("reflectance").state == "DONE"
        assert live.session.results["reflectance"].n_frames < 10
    finally:
        runner.close(empty_scene)
