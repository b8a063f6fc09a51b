"""The AppFusion tab in the 3D viewport's sidebar: draws state, never computes."""
import bpy

from ..core.session import STAGES

SHOW_PROGRESS = {"RUNNING", "DONE", "CANCELLED", "FAILED"}
STATE_ICONS = {"DONE": "CHECKMARK", "FAILED": "ERROR", "CANCELLED": "PAUSE", "SKIPPED": "FORWARD",
               "RUNNING": "PLAY", "PENDING": "BLANK1"}


def draw_source(layout, props) -> None:
    box = layout.box()
    box.prop(props, "source")
    if props.source == "RECORDING":
        box.prop(props, "recording_path")
        box.prop(props, "playback_rate")
    elif props.source == "VIRTUAL":
        row = box.row(align=True)
        row.prop(props, "preset")
        row.prop(props, "seed")
        box.prop(props, "frames")
    else:
        if props.device_model:
            box.label(text=f"Kinect {props.device_model}, serial {props.device_serial or '?'}", icon="CAMERA_DATA")
        else:
            box.label(text="Kinect v1: opens when a stage starts", icon="CAMERA_DATA")
        box.prop(props, "tilt_deg", slider=True)
        box.prop(props, "led")
        if props.recording_path:
            box.label(text=f"recording to {props.recording_path}")


def draw_stages(layout, props) -> None:
    col = layout.column(align=True)
    rows = {r.name: r for r in props.stages} if len(props.stages) == len(STAGES) else {}
    for name in STAGES:
        st = rows.get(name)
        row = col.row(align=True)
        split = row.split(factor=0.38, align=True)
        split.operator(f"appfusion.stage_{name}", text=name.title(),
                       icon=STATE_ICONS.get(st.state if st else "PENDING", "BLANK1"))
        if st is not None and st.state in SHOW_PROGRESS:
            split.progress(factor=st.fraction, type="BAR", text=(st.message or st.state.title())[:60])
        else:
            split.label(text=st.state.title() if st else "Pending")
    row = layout.row(align=True)
    row.operator("appfusion.scan_all", text="Scan All", icon="PLAY")
    if props.active_stage:
        row.operator("appfusion.finish_capture", text="Finish", icon="CHECKMARK")
        row.operator("appfusion.cancel_stage", text="Cancel", icon="CANCEL")


def draw_live(layout, props) -> None:
    if props.active_stage or props.fps or props.samples:
        col = layout.column(align=True)
        col.label(text=f"{props.fps:.1f} fps, {props.samples} samples, preview {props.preview_hz:.1f} Hz")
        if props.frames_dropped:
            col.label(text=f"{props.frames_dropped} frames dropped", icon="ERROR")
    layout.prop(props, "preview_view", expand=True)


def draw_clusters(layout, props) -> None:
    if not props.clusters:
        return
    box = layout.box()
    box.label(text="Clusters")
    for k, c in enumerate(props.clusters):
        r = box.row()
        r.prop(c, "color", text="")
        err = f" ±{c.rho_s_sigma:.3f}" if c.rho_s_sigma > 0 else ""
        r.label(text=f"{k}: α {c.alpha:.3f}  ρs {max(c.rho_s):.3f}{err}  n {c.count}",
                icon="ERROR" if c.rho_s_uncertain else "NONE")
    row = box.row(align=True)
    row.operator("appfusion.paint_clusters", icon="BRUSH_DATA")
    if props.painting:
        row.operator("appfusion.apply_painted_clusters", icon="CHECKMARK")


def draw_settings(layout, props) -> None:
    box = layout.box()
    box.label(text="Settings")
    for key in ("n_clusters", "n_points", "integrator", "texture_size", "scan_name", "output_dir",
                "ir_calibration_path"):
        box.prop(props, key)


def draw_warnings(layout, props) -> None:
    shown = [w.text for w in props.warnings] or ([props.warning] if props.warning else [])
    if not shown:
        return
    box = layout.box()
    for text in shown[-4:]:
        box.label(text=text, icon="ERROR")


class VIEW3D_PT_appfusion(bpy.types.Panel):
    bl_label = "AppFusion"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "AppFusion"

    def draw(self, context):
        props = context.scene.appfusion
        layout = self.layout
        draw_source(layout, props)
        draw_stages(layout, props)
        draw_live(layout, props)
        draw_clusters(layout, props)
        draw_warnings(layout, props)
        draw_settings(layout, props)


CLASSES = (VIEW3D_PT_appfusion,)
