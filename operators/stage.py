"""One operator runs any stage (or all of them): modal in the UI, to the end in execute()."""
import bpy

from ..appfusion_addon import preferences, runner
from ..core.session import STAGES, StageOrderError

STAGE_ITEMS = tuple((s, s.title(), f"Run the {s} stage") for s in STAGES) + (
    ("ALL", "Scan All", "Run every stage in order"),)


def _open_kw(context):
    prefs = preferences.get(context)
    return {"data_folder": prefs.data_folder if prefs else None,
            "device_index": prefs.device_index if prefs else 0}


class APPFUSION_OT_run_stage(bpy.types.Operator):
    """Run an AppFusion stage; ESC or right-click cancels and keeps what was captured"""

    bl_idname = "appfusion.run_stage"
    bl_label = "Run AppFusion Stage"
    bl_options = {"REGISTER"}

    stage: bpy.props.EnumProperty(items=STAGE_ITEMS, name="Stage")
    budget_ms: bpy.props.FloatProperty(name="Tick budget (ms)", default=20.0, min=1.0, max=1000.0)

    _timer = None
    _queue: list

    def _stages(self):
        return list(STAGES) if self.stage == "ALL" else [self.stage]

    def execute(self, context):
        try:
            runner.run_to_end(context.scene, self._stages(), **_open_kw(context))
        except (StageOrderError, ValueError, FileNotFoundError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"AppFusion: {self.stage.lower()} finished")
        return {"FINISHED"}

    def invoke(self, context, event):
        live = runner.get_or_open(context.scene, **_open_kw(context))
        self._queue = [s for s in self._stages() if s not in live.session.done] or [self.stage]
        if not self._next(context):
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.03, window=context.window)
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
            self.report({"WARNING"}, "AppFusion: stage cancelled; the recording and its state are kept")
            return {"CANCELLED"}
        if event.type == "TIMER":
            still = runner.tick(context.scene, self.budget_ms / 1000.0)
            for area in context.screen.areas if context.screen else ():
                area.tag_redraw()
            if not still:
                if self._queue and self._next(context):
                    return {"RUNNING_MODAL"}
                self._end(context)
                return {"FINISHED"}
        return {"PASS_THROUGH"}

    def _end(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None


CLASSES = (APPFUSION_OT_run_stage,)
