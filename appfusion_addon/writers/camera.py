"""A preview camera aimed at the scan, and a turntable that circles it."""
from __future__ import annotations

import math

import bpy
import numpy as np
from bpy_extras import anim_utils
from mathutils import Vector

from .tags import tag


def look_at_camera(name: str, scan: str, position, target, lens_mm: float = 50.0, collection=None):
    """A camera at ``position`` looking at ``target`` (board frame, metres)."""
    cam_data = tag(bpy.data.cameras.new(name), scan)
    cam_data.lens = lens_mm
    cam_data.clip_start = 0.01
    cam = tag(bpy.data.objects.new(name, cam_data), scan)
    (collection or bpy.context.scene.collection).objects.link(cam)
    aim(cam, position, target)
    return cam


def aim(cam, position, target) -> None:
    cam.location = Vector(position)
    direction = Vector(target) - Vector(position)
    cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()


def framing(center, radius: float, lens_mm: float = 50.0, sensor_mm: float = 36.0,
            azimuth_deg: float = -60.0, elevation_deg: float = 25.0, margin: float = 1.25):
    """Where a camera sits to fit a sphere of ``radius`` about ``center`` in its view."""
    half_fov = math.atan(0.5 * sensor_mm / lens_mm)
    dist = margin * radius / math.sin(half_fov)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    offset = dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return np.asarray(center, np.float64) + offset


def write_turntable(name: str, scan: str, camera, center, frames: int = 48, collection=None):
    """An empty at ``center`` that turns once about z over ``frames``; the camera rides on it."""
    pivot = tag(bpy.data.objects.new(name, None), scan)
    pivot.location = Vector(center)
    (collection or bpy.context.scene.collection).objects.link(pivot)
    # matrix_world of freshly placed objects is only computed by a depsgraph update;
    # without one both read as identity and the camera would land on the pivot.
    bpy.context.view_layer.update()
    world_matrix = camera.matrix_world.copy()
    camera.parent = pivot
    camera.matrix_parent_inverse = pivot.matrix_world.inverted()
    camera.matrix_world = world_matrix
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    pivot.keyframe_insert("rotation_euler", index=2, frame=1)
    pivot.rotation_euler = (0.0, 0.0, 2.0 * math.pi)
    pivot.keyframe_insert("rotation_euler", index=2, frame=frames + 1)
    anim = pivot.animation_data
    tag(anim.action, scan)
    # Slotted actions (4.4+): the F-curves live in the slot's channel bag.
    bag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)
    for fc in bag.fcurves:
        for key in fc.keyframe_points:
            key.interpolation = "LINEAR"  # constant speed, no ease in/out
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    return pivot
