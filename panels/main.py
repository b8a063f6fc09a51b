"""The AppFusion tab in the 3D viewport's sidebar."""
import bpy

from ..core.session import STAGES


class VIEW3D_PT_appfusion(bpy.types.Panel):
    bl_label = "AppFusion"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "AppFusion"

    def draw(self, context):
        props = context.scene.appfusion
        layout = self.layout
        box = layout.box()
        box.prop(props, "source")
        if props.source == "RECORDING":
            box.prop(props, "recording_path")
        elif props.source == "VIRTUAL":
            box.prop(props, "preset")
            box.prop(props, "seed")

        col = layout.column(align=True)
        for name in STAGES:
            row_state = props.stages[STAGES.index(name)] if len(props.stages) == len(STAGES) else None
            row = col.row(align=True)
            op = row.operator("appfusion.run_stage", text=name.title())
            op.stage = name
            if row_state is not None and row_state.state in {"RUNNING", "DONE", "CANCELLED"}:
                row.progress(factor=row_state.fraction, type="BAR",
                             text=row_state.message or row_state.state.title())
            elif row_state is not None:
                row.label(text=row_state.state.title())
        layout.operator("appfusion.run_stage", text="Scan All", icon="PLAY").stage = "ALL"

        if props.fps or props.samples:
            layout.label(text=f"{props.fps:.1f} fps, {props.samples} samples")
        if props.clusters:
            box = layout.box()
            box.label(text="Clusters")
            for c in props.clusters:
                r = box.row()
                r.prop(c, "color", text="")
                r.label(text=f"α {c.alpha:.3f}  ρs {max(c.rho_s):.3f}  n {c.count}")
        if props.warning:
            layout.label(text=props.warning, icon="ERROR")

        box = layout.box()
        box.label(text="Settings")
        for key in ("n_clusters", "n_points", "integrator", "texture_size", "output_dir"):
            box.prop(props, key)


CLASSES = (VIEW3D_PT_appfusion,)
