"""Scene-level settings and progress state (small values only; bulk data lives on disk)."""
import bpy

from ..core.session import STAGES

SOURCE_ITEMS = (
    ("VIRTUAL", "Virtual Kinect", "Simulated sensor with ground truth (no hardware needed)"),
    ("RECORDING", "Recording", "An AppFusion recording (.afrec folder) on disk"),
    ("DEVICE", "Kinect v1", "A Kinect v1 on USB"),
)
PRESET_ITEMS = tuple((p, p, f"Virtual Kinect preset '{p}'") for p in (
    "three-materials", "fig7-ball", "diffuse-only", "spot", "bunny", "white-sheet"))
INTEGRATOR_ITEMS = (
    ("fast", "Fast", "Spherical-harmonic diffuse and prefiltered specular (tiny memory)"),
    ("haar", "Haar wavelets", "The paper's double-product wavelet integrator"),
    ("exact", "Exact", "Brute-force sum over the environment (reference, slow)"),
)
TEXTURE_ITEMS = tuple((str(s), f"{s}²", f"{s} x {s} texels") for s in (512, 1024, 2048, 4096))
LED_ITEMS = tuple((n, n.replace("_", " ").title(), f"LED {n.lower()}") for n in (
    "OFF", "GREEN", "RED", "YELLOW", "BLINK_GREEN", "BLINK_RED_YELLOW"))
VIEW_ITEMS = (
    ("af_preview", "Appearance", "Cluster colours, then the diffuse albedo as it converges"),
    ("af_coverage", "Coverage", "Red where points still lack samples, green once they have enough"),
    ("af_highlight", "Highlight seen", "Green where the IR saw a point's own highlight (its cluster measured), "
     "red where its cluster was voted from neighbours"),
)
STATE_ITEMS = (
    ("PENDING", "Pending", ""), ("RUNNING", "Running", ""), ("DONE", "Done", ""),
    ("SKIPPED", "Skipped", ""), ("CANCELLED", "Cancelled", ""), ("FAILED", "Failed", ""),
)


class AppFusionStageStatus(bpy.types.PropertyGroup):
    state: bpy.props.EnumProperty(items=STATE_ITEMS, default="PENDING")
    fraction: bpy.props.FloatProperty(min=0.0, max=1.0, subtype="FACTOR")
    message: bpy.props.StringProperty()


class AppFusionCluster(bpy.types.PropertyGroup):
    color: bpy.props.FloatVectorProperty(subtype="COLOR", size=3, min=0.0, max=1.0)
    alpha: bpy.props.FloatProperty(description="Ward roughness alpha")
    rho_s: bpy.props.FloatVectorProperty(size=3, description="Specular intensity (RGB)")
    rho_s_sigma: bpy.props.FloatProperty(description="One standard error of rho_s, its largest channel "
                                         "(0: not measured)")
    rho_s_uncertain: bpy.props.BoolProperty(description="rho_s is uncertain: the RGB frames caught no "
                                            "highlight of this cluster")
    count: bpy.props.IntProperty(description="Points in the cluster")


class AppFusionWarning(bpy.types.PropertyGroup):
    stage: bpy.props.StringProperty()
    text: bpy.props.StringProperty()


def _runner_call(name: str):
    """An update callback forwarding to the runner (imported late: registration stays light)."""
    def update(self, context):
        from . import runner

        getattr(runner, name)(context.scene)
    return update


class AppFusionSettings(bpy.types.PropertyGroup):
    source: bpy.props.EnumProperty(name="Source", items=SOURCE_ITEMS, default="VIRTUAL")
    recording_path: bpy.props.StringProperty(name="Recording", subtype="DIR_PATH",
                                             description="Folder of an AppFusion recording (.afrec)")
    preset: bpy.props.EnumProperty(name="Preset", items=PRESET_ITEMS, default="three-materials")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)
    frames: bpy.props.IntProperty(name="Frames", default=0, min=0, max=100000,
                                  description="Virtual Kinect frames in all (0 = preset default)")
    n_points: bpy.props.IntProperty(name="Points", default=100_000, min=1_000, max=2_000_000)
    n_clusters: bpy.props.IntProperty(name="Clusters", default=3, min=1, max=16)
    integrator: bpy.props.EnumProperty(name="Integrator", items=INTEGRATOR_ITEMS, default="fast")
    texture_size: bpy.props.EnumProperty(name="Texture size", items=TEXTURE_ITEMS, default="2048")
    output_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH",
                                         description="Folder for the scan's asset (blank: the data folder)")
    scan_name: bpy.props.StringProperty(name="Scan name", default="AppFusionScan")
    ir_calibration_path: bpy.props.StringProperty(
        name="IR calibration", subtype="DIR_PATH",
        description="A white-sheet recording (.afrec) of this Kinect: its IR response and the emitter's gain "
                    "per direction, used when the scan's own recording has no calibrate phase")
    playback_rate: bpy.props.FloatProperty(
        name="Playback speed", default=1.0, min=0.0, max=16.0,
        description="Recordings play back at this multiple of their recorded rate (0: as fast as the stages go)")
    preview_view: bpy.props.EnumProperty(name="View", items=VIEW_ITEMS, default="af_preview",
                                         update=_runner_call("show_view"))
    tilt_deg: bpy.props.FloatProperty(name="Tilt (degrees)", default=0.0, min=-27.0, max=27.0,
                                      description="Kinect motor tilt", update=_runner_call("apply_tilt"))
    led: bpy.props.EnumProperty(name="LED", items=LED_ITEMS, default="GREEN", update=_runner_call("apply_led"))
    device_model: bpy.props.StringProperty(name="Model")
    device_serial: bpy.props.StringProperty(name="Serial")
    frames_dropped: bpy.props.IntProperty(name="Frames dropped")
    preview_hz: bpy.props.FloatProperty(name="Preview refresh rate")
    warnings: bpy.props.CollectionProperty(type=AppFusionWarning)
    painting: bpy.props.BoolProperty(description="The cluster paint mesh is out for painting")
    active_stage: bpy.props.StringProperty()
    stages: bpy.props.CollectionProperty(type=AppFusionStageStatus)
    clusters: bpy.props.CollectionProperty(type=AppFusionCluster)
    fps: bpy.props.FloatProperty(name="Frames per second")
    samples: bpy.props.IntProperty(name="Samples")
    warning: bpy.props.StringProperty(name="Warning")
    session_dir: bpy.props.StringProperty(description="Where this scan's session state is saved")

    def stage(self, name: str) -> AppFusionStageStatus:
        """The status row of stage ``name``, created on first use (in stage order)."""
        if len(self.stages) != len(STAGES):
            self.stages.clear()
            for s in STAGES:
                self.stages.add().name = s
        return self.stages[STAGES.index(name)]


CLASSES = (AppFusionStageStatus, AppFusionCluster, AppFusionWarning, AppFusionSettings)


def attach():
    from . import persistence

    bpy.types.Scene.appfusion = bpy.props.PointerProperty(type=AppFusionSettings)
    persistence.attach()


def detach():
    from . import persistence

    persistence.detach()
    del bpy.types.Scene.appfusion
