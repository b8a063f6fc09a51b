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


@pytest.mark.parametrize("state", ["PENDING", "RUNNING", "DONE", "CANCELLED", "FAILED"])
def test_panel_draws_in_every_state(empty_scene, blender, state):
    from appfusion.panels.main import VIEW3D_PT_appfusion

    props = empty_scene.appfusion
    props.stage("geometry").state = state
    props.stage("geometry").fraction = 0.4
    c = props.clusters.add()
    c.alpha, c.count = 0.2, 10
    props.warning = "markers not seen" if state == "FAILED" else ""
    log = []
    panel = type("P", (), {"layout": _Layout(log)})()
    VIEW3D_PT_appfusion.draw(panel, blender.context)
    names = [n for n, _, _ in log]
    assert names.count("operator") == 7
    assert ("progress" in names) == (state in {"RUNNING", "DONE", "CANCELLED"})


def test_check_dependencies_operator(blender):
    assert blender.ops.appfusion.check_dependencies() == {"FINISHED"}


def test_stage_out_of_order_is_refused(empty_scene, blender, tmp_path):
    props = empty_scene.appfusion
    props.output_dir = str(tmp_path)
    with pytest.raises(RuntimeError, match="needs geometry"):
        blender.ops.appfusion.run_stage(stage="albedo")
