"""Check that the numeric stack the add-on bundles imports in this Blender."""
import bpy

from ..appfusion_addon import dependencies


class APPFUSION_OT_check_dependencies(bpy.types.Operator):
    """Import every library AppFusion needs and report their versions"""

    bl_idname = "appfusion.check_dependencies"
    bl_label = "Check AppFusion Dependencies"

    def execute(self, context):
        found, missing = dependencies.probe()
        for name, version in found.items():
            self.report({"INFO"}, f"{name} {version}")
        if missing:
            for name, why in missing.items():
                self.report({"WARNING"}, f"{name}: {why}")
            self.report({"ERROR"}, "missing: " + ", ".join(missing))
            return {"CANCELLED"}
        return {"FINISHED"}


CLASSES = (APPFUSION_OT_check_dependencies,)
