"""register() / unregister() for every class and property the add-on adds."""
import bpy

from .. import operators, panels
from . import preferences, properties
from .version_check import check_blender_version

CLASSES = properties.CLASSES + preferences.CLASSES + operators.CLASSES + panels.CLASSES


def register():
    check_blender_version(tuple(bpy.app.version))
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.attach()


def unregister():
    properties.detach()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
