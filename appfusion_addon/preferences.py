"""Add-on preferences: where scans live and which device to use."""
import bpy

from .addon_id import ROOT_PACKAGE
from .properties import TEXTURE_ITEMS


class AppFusionPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    data_folder: bpy.props.StringProperty(
        name="Data folder", subtype="DIR_PATH",
        description="Recordings and session state go here; nothing is written outside it")
    device_index: bpy.props.IntProperty(
        name="Device index", default=0, min=0, max=15,
        description="Which Kinect to open when several are plugged in")
    texture_size: bpy.props.EnumProperty(name="Default texture size", items=TEXTURE_ITEMS, default="2048")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "data_folder")
        col.prop(self, "device_index")
        col.prop(self, "texture_size")


def get(context=None):
    """The preferences, or None when the add-on is not enabled (e.g. loaded by a script)."""
    ctx = context or bpy.context
    addon = ctx.preferences.addons.get(ROOT_PACKAGE)
    return addon.preferences if addon else None


CLASSES = (AppFusionPreferences,)
