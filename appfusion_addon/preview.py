"""The live preview in the viewport: sample points coloured by what the stage knows.

One mesh object of loose vertices per scan (``<scan>_preview``) carries two colour
attributes updated with ``foreach_set``: ``af_preview`` (cluster colour, then rho_d) and
``af_coverage`` (red where a point still lacks samples, green once it has enough), so
the user sees where to point the sensor next. A geometry-nodes modifier draws the
vertices as points, and its material shows whichever attribute the panel's view picks.
A wire frustum object follows the camera; during geometry the fused surface
(``<scan>_surface``) is refreshed at a low rate.
"""
from __future__ import annotations

import time

import bpy
import numpy as np

# cluster_palette, coverage_colors and label_colors are also imported from here (results, painting)
from .colors import (COVERAGE_ATTR, HIGHLIGHT_ATTR, PREVIEW_ATTR, cluster_palette, coverage_colors,  # noqa: F401
                     label_colors, rgba)

MIN_INTERVAL_S = 0.15  # point colours at most ~6-7 Hz: above the 5 Hz goal, light on the main thread
SURFACE_INTERVAL_S = 2.0  # the fused surface is big: refresh it rarely
POINT_RADIUS_M = 0.0015
ATTRS = (PREVIEW_ATTR, COVERAGE_ATTR, HIGHLIGHT_ATTR)
NODE_GROUP = "AppFusion Points"


def _replace_if(obj, stale: bool):
    if obj is not None and stale:
        data = obj.data
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0:
            bpy.data.meshes.remove(data)
        return None
    return obj


def _points_node_group():
    ng = bpy.data.node_groups.get(NODE_GROUP)
    if ng is not None:
        return ng
    ng = bpy.data.node_groups.new(NODE_GROUP, "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    gin, gout = ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")
    to_pts = ng.nodes.new("GeometryNodeMeshToPoints")
    to_pts.inputs["Radius"].default_value = POINT_RADIUS_M
    ng.links.new(gin.outputs[0], to_pts.inputs["Mesh"])
    ng.links.new(to_pts.outputs["Points"], gout.inputs[0])
    return ng


def _attribute_material(name: str, attr: str):
    """An emission-like material that shows colour attribute ``attr`` (viewport and renders)."""
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = bpy.data.materials.new(name)
        nt = mat.node_tree
        bsdf = nt.nodes.get("Principled BSDF")
        node = nt.nodes.new("ShaderNodeAttribute")
        node.name = "af_attribute"
        nt.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
        nt.links.new(node.outputs["Color"], bsdf.inputs["Emission Color"])
        bsdf.inputs["Emission Strength"].default_value = 0.6
    mat.node_tree.nodes["af_attribute"].attribute_name = attr
    return mat


def ensure_preview(scene, name: str, points_board: np.ndarray):
    """The preview object with one vertex per sample point (re-created if N changed)."""
    n = len(points_board)
    obj = bpy.data.objects.get(name)
    obj = _replace_if(obj, obj is not None and (obj.type != "MESH" or len(obj.data.vertices) != n))
    if obj is None:
        mesh = bpy.data.meshes.new(name)
        mesh.vertices.add(n)
        mesh.vertices.foreach_set("co", np.asarray(points_board, np.float32).ravel())
        for attr in ATTRS:
            mesh.color_attributes.new(attr, "FLOAT_COLOR", "POINT")
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(obj)
        mod = obj.modifiers.new("AppFusion points", "NODES")
        mod.node_group = _points_node_group()
        mesh.materials.append(_attribute_material(f"{name}_material", ATTRS[0]))
    if obj.name not in scene.collection.all_objects:
        scene.collection.objects.link(obj)
    return obj


def show_attribute(obj, attr: str) -> None:
    """Point the preview's material and active colour at ``attr`` (one of ATTRS)."""
    mesh = obj.data
    if attr in mesh.color_attributes:
        mesh.color_attributes.active_color = mesh.color_attributes[attr]
    for mat in mesh.materials:
        if mat is not None and mat.node_tree and "af_attribute" in mat.node_tree.nodes:
            mat.node_tree.nodes["af_attribute"].attribute_name = attr


def set_colors(obj, attr: str, rgb: np.ndarray) -> None:
    set_buffer(obj, attr, rgba(rgb).ravel())


def set_buffer(obj, attr: str, flat_rgba: np.ndarray) -> None:
    """Copy a flat (N * 4,) float32 RGBA buffer into colour attribute ``attr`` (made if a
    points object from an older version lacks it)."""
    attrs = obj.data.color_attributes
    (attrs.get(attr) or attrs.new(attr, "FLOAT_COLOR", "POINT")).data.foreach_set("color", flat_rgba)
    obj.data.update()


def ensure_surface(scene, name: str, vertices: np.ndarray, faces: np.ndarray):
    """A triangle mesh object (the fused surface, or the mesh painted by hand), rebuilt in place."""
    obj = bpy.data.objects.get(name)
    obj = _replace_if(obj, obj is not None and obj.type != "MESH")
    mesh = obj.data if obj is not None else bpy.data.meshes.new(name)
    v = np.asarray(vertices, np.float32).reshape(-1, 3)
    f = np.asarray(faces, np.int32).reshape(-1, 3)
    if len(mesh.vertices) != len(v) or len(mesh.polygons) != len(f):
        mesh.clear_geometry()
        mesh.vertices.add(len(v))
        mesh.loops.add(3 * len(f))
        mesh.polygons.add(len(f))
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * len(f), 3, dtype=np.int32))
        mesh.loops.foreach_set("vertex_index", f.ravel())
    mesh.vertices.foreach_set("co", v.ravel())
    mesh.update()
    if obj is None:
        obj = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(obj)
    return obj


def ensure_frustum(scene, name: str, T_board_cam: np.ndarray, scale_m: float = 0.08):
    """A wire pyramid showing the camera (OpenCV axes: z forward, y down)."""
    obj = bpy.data.objects.get(name)
    if obj is None:
        w, h = 0.55 * scale_m, 0.42 * scale_m
        verts = [(0, 0, 0), (-w, -h, scale_m), (w, -h, scale_m), (w, h, scale_m), (-w, h, scale_m)]
        edges = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(verts, edges, [])
        obj = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(obj)
    obj.matrix_world = [list(r) for r in np.asarray(T_board_cam, np.float64)]
    return obj


class PreviewState:
    """Throttles refreshes and remembers what was last shown.

    refresh_times: perf_counter() of each refresh that wrote point colours (either attribute:
    the panel's and the benchmark's rate); appearance_times: those that wrote ``af_preview``.
    """

    def __init__(self):
        self.last_refresh = -np.inf
        self.last_surface = -np.inf
        self.refresh_times: list[float] = []
        self.appearance_times: list[float] = []
        self.view = ATTRS[0]

    def due(self, now: float | None = None) -> bool:
        now = time.perf_counter() if now is None else now
        return now - self.last_refresh >= MIN_INTERVAL_S

    def update(self, scene, scan_name: str, points_board: np.ndarray | None, preview: dict,
               buffers: dict[str, np.ndarray], force: bool = False) -> bool:
        """Show the payload when a refresh is due (or ``force``); returns True if it did.

        preview: the merged payload (frustum, fused surface). buffers: flat RGBA point colours
        by attribute (colors.point_buffers), worked out off the main thread where it can be."""
        now = time.perf_counter()
        if not (force or self.due(now)):
            return False
        if "T_board_depth" in preview:
            ensure_frustum(scene, f"{scan_name}_camera", preview["T_board_depth"])
        if "surface_vertices" in preview and (force or now - self.last_surface >= SURFACE_INTERVAL_S):
            ensure_surface(scene, f"{scan_name}_surface", preview["surface_vertices"], preview["surface_faces"])
            self.last_surface = now
        n = len(points_board) if points_board is not None else 0
        shown = {a: b for a, b in buffers.items() if n and len(b) == 4 * n}
        if shown:
            obj = ensure_preview(scene, f"{scan_name}_preview", points_board)
            for attr, buf in shown.items():
                set_buffer(obj, attr, buf)
            show_attribute(obj, self.view)
            self.refresh_times.append(now)
            if PREVIEW_ATTR in shown:
                self.appearance_times.append(now)
        self.last_refresh = now
        return True

    def rate_hz(self, window_s: float = 3.0) -> float:
        """Point refreshes per second over the last ``window_s``."""
        if len(self.refresh_times) < 2:
            return 0.0
        t = [x for x in self.refresh_times if self.refresh_times[-1] - x <= window_s]
        return (len(t) - 1) / max(t[-1] - t[0], 1e-6) if len(t) > 1 else 0.0
