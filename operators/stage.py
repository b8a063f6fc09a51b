"""The stage operators: modal in the UI (ticks of <= 20 ms of main-thread work), to the end in execute().

From a button (invoke) the stage runs in a worker thread and each 20 ms timer event applies
what it reported (``runner.tick``); the 3D views redraw only when that changed something.

``appfusion.run_stage`` takes the stage as an enum; ``appfusion.stage_<name>`` (one per
stage) and ``appfusion.scan_all`` are the panel's buttons. ESC or right-click cancels and
keeps what was recorded and checkpointed; starting the stage again resumes it. In
background mode (tests, batch scripts) Blender calls execute(), which runs to the end.
"""
import bpy

from ..appfusion_addon import preferences, runner
from ..core.session import STAGES, StageOrderError

STAGE_ITEMS = tuple((s, s.title(), f"Run the {s} stage") for s in STAGES) + (
    ("ALL", "Scan All", "Run every stage in order"),)
TIMER_S = 0.02


def _open_kw(context):
    prefs = preferences.get(context)
    return {"data_folder": prefs.data_folder if prefs else None,
            "device_index": prefs.device_index if prefs else 0}


def _redraw(context) -> None:
    """The 3D views (the preview and the sidebar's panel) draw again."""
    for area in context.screen.areas if context.screen else ():
        if area.type == "VIEW_3D":
            area.tag_redraw()


class StageOperatorBase:
    """Shared by every stage operator: ``_stages(context)`` says which stages it runs."""

    bl_options = {"REGISTER"}

    budget_ms: bpy.props.FloatProperty(name="Tick budget (ms)", default=20.0, min=1.0, max=1000.0)

    _timer = None
    _queue: list

    def _stages(self, context) -> list[str]:
        raise NotImplementedError

    def execute(self, context):
        try:
            runner.run_to_end(context.scene, self._stages(context), **_open_kw(context))
        except (StageOrderError, runner.ScanFailed, ValueError, FileNotFoundError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"AppFusion: {', '.join(self._stages(context))} finished")
        return {"FINISHED"}

    def invoke(self, context, event):
        try:
            live = runner.get_or_open(context.scene, **_open_kw(context))
        except (ValueError, FileNotFoundError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        wanted = self._stages(context)
        self._queue = [s for s in wanted if s not in live.session.done] or wanted[-1:]
        if not self._next(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_S, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _next(self, context) -> bool:
        stage = self._queue.pop(0)
        try:
            runner.start_stage(context.scene, stage, **_open_kw(context))
        except StageOrderError as e:
            self.report({"ERROR"}, str(e))
            return False
        return True

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"} and event.value == "PRESS":
            runner.cancel(context.scene)
            self._end(context)
            self.report({"WARNING"}, "AppFusion: stage cancelled; the recording and its checkpoint are kept")
            return {"CANCELLED"}
        if event.type == "TIMER":
            still = runner.tick(context.scene, self.budget_ms / 1000.0)
            if runner.take_redraw(context.scene):
                _redraw(context)
            if not still:
                err = runner.last_error(context.scene)
                if err:
                    self._end(context)
                    self.report({"ERROR"}, f"AppFusion: {err}")
                    return {"CANCELLED"}
                if self._queue and self._next(context):
                    return {"RUNNING_MODAL"}
                self._end(context)
                return {"FINISHED"}
        return {"PASS_THROUGH"}

    def cancel(self, context):
        # Blender ends the operator (file load, window closed): stop the stage, keep its state
        runner.cancel(context.scene)
        self._end(context)

    def _end(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        _redraw(context)        # the panel shows how the stage ended


class APPFUSION_OT_run_stage(StageOperatorBase, bpy.types.Operator):
    """Run an AppFusion stage; ESC or right-click cancels and keeps what was captured"""

    bl_idname = "appfusion.run_stage"
    bl_label = "Run AppFusion Stage"

    stage: bpy.props.EnumProperty(items=STAGE_ITEMS, name="Stage")

    def _stages(self, context):
        return list(STAGES) if self.stage == "ALL" else [self.stage]


def _one_stage_operator(stage: str):
    def stages(self, context):
        return [stage]
    return type(f"APPFUSION_OT_stage_{stage}", (StageOperatorBase, bpy.types.Operator), {
        "__doc__": f"Run the {stage} stage; ESC or right-click cancels and keeps what was captured",
        "bl_idname": f"appfusion.stage_{stage}", "bl_label": f"AppFusion {stage.title()}", "_stages": stages})


STAGE_OPERATORS = {s: _one_stage_operator(s) for s in STAGES}


class APPFUSION_OT_scan_all(StageOperatorBase, bpy.types.Operator):
    """Run every stage that has not finished, in order"""

    bl_idname = "appfusion.scan_all"
    bl_label = "AppFusion Scan All"

    def _stages(self, context):
        return list(STAGES)


class APPFUSION_OT_cancel_stage(bpy.types.Operator):
    """Cancel the running stage (as ESC does); its recording and checkpoint are kept"""

    bl_idname = "appfusion.cancel_stage"
    bl_label = "Cancel AppFusion Stage"

    def execute(self, context):
        runner.cancel(context.scene)
        return {"FINISHED"}


class APPFUSION_OT_finish_capture(bpy.types.Operator):
    """Stop capturing: the running stage fuses the frames it has and finishes"""

    bl_idname = "appfusion.finish_capture"
    bl_label = "Finish Capture"

    def execute(self, context):
        runner.finish_capture(context.scene)
        return {"FINISHED"}


CLASSES = (APPFUSION_OT_run_stage, *STAGE_OPERATORS.values(), APPFUSION_OT_scan_all,
           APPFUSION_OT_cancel_stage, APPFUSION_OT_finish_capture)
