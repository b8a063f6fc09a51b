"""Painting cluster assignments by hand (paper §5.2): put the labels out for the brush, read them back."""
import bpy

from ..appfusion_addon import runner
from .stage import _open_kw


class APPFUSION_OT_paint_clusters(bpy.types.Operator):
    """Put the cluster labels on the fused surface as a colour attribute, ready for the paint brush"""

    bl_idname = "appfusion.paint_clusters"
    bl_label = "Paint Clusters"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..appfusion_addon import painting

        try:
            live = runner.get_or_open(context.scene, **_open_kw(context))
            obj = painting.begin(context.scene, live)
        except (ValueError, FileNotFoundError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        view = context.view_layer
        for o in view.objects:
            o.select_set(False)
        obj.select_set(True)
        view.objects.active = obj
        if context.area is not None and context.area.type == "VIEW_3D":
            bpy.ops.object.mode_set(mode="VERTEX_PAINT")
        self.report({"INFO"}, f"paint {obj.name}: one colour per cluster, white for a new cluster")
        return {"FINISHED"}


class APPFUSION_OT_apply_painted_clusters(bpy.types.Operator):
    """Read the painted clusters back, refit alpha and rho_s without rescanning, update the material"""

    bl_idname = "appfusion.apply_painted_clusters"
    bl_label = "Apply Painted Clusters"
    bl_options = {"REGISTER", "UNDO"}

    refinalize: bpy.props.BoolProperty(
        name="Update the asset", default=True,
        description="Bake the scan's maps again (in a worker thread) so its material shows the new clusters")

    def execute(self, context):
        from ..appfusion_addon import painting

        scene = context.scene
        if context.object is not None and context.object.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        try:
            live = runner.get_or_open(scene, **_open_kw(context))
            moved = painting.apply(scene, live)
        except (ValueError, FileNotFoundError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{moved} points moved between clusters; alpha refitted")
        if moved and self.refinalize and "finalize" in live.session.done:
            live.session.done.remove("finalize")   # stale: its maps show the old clusters
            live.session.save()
            if bpy.app.background:
                runner.run_to_end(scene, ["finalize"])
            else:
                runner.start_stage(scene, "finalize", threaded=True)
                bpy.app.timers.register(lambda: 0.1 if runner.tick(scene) else None)
        return {"FINISHED"}


CLASSES = (APPFUSION_OT_paint_clusters, APPFUSION_OT_apply_painted_clusters)
