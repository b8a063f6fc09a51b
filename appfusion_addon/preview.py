"""The live preview in the viewport: sample points coloured by what the stage knows.

One mesh object of loose vertices per scan (``<scan>_preview``) carries two colour
attributes updated with ``foreach_set``: ``af_preview`` (cluster colour, then rho_d) and
``af_coverage`` (red where a point still lacks samples, green once it has enough), so
the user sees where to point the sensor next. A wire frustum object follows the camera.
"""
from __future__ import annotations

import colorsys
import time

import bpy
import numpy as np

COVERAGE_TARGET = 5  # samples per point considered enough (the albedo figures use >= 5 views)
MIN_INTERVAL_S = 0.15  # refresh at most ~6-7 Hz: above the 5 Hz goal, light on the main thread


def cluster_palette(k: int) -> np.ndarray:
    """k distinct colours, (k, 3) float32 in 0..1."""
    return np.array([colorsys.hsv_to_rgb((i / max(k, 1) + 0.03) % 1.0, 0.75, 0.95) for i in range(k)],
                    np.float32).reshape(-1, 3)


def coverage_colors(counts: np.ndarray, target: int = COVERAGE_TARGET) -> np.ndarray:
    """(N,) sample counts -> (N, 3): red (none) through yellow to green (target or more)."""
    f = np.clip(np.asarray(counts, np.float32) / float(target), 0.0, 1.0)[:, None]
    red, green = np.array([0.9, 0.1, 0.1], np.float32), np.array([0.1, 0.85, 0.2], np.float32)
    return (1.0 - f) * red + f * green


def _rgba(rgb: np.ndarray) -> np.ndarray:
    out = np.ones((len(rgb), 4), np.float32)
    out[:, :3] = np.clip(rgb, 0.0, 1.0)
    return out


def ensure_preview(scene, name: str, points_board: np.ndarray):
    """The preview object with one vertex per sample point (re-created if N changed)."""
    obj = bpy.data.objects.get(name)
    n = len(points_board)
    if obj is not None and (obj.type != "MESH" or len(obj.data.vertices) != n):
        mesh = obj.data
        bpy.data.objects.remove(obj)
        if mesh.users == 0:
            bpy.data.meshes.remove(mesh)
        obj = None
    if obj is None:
        mesh = bpy.data.meshes.new(name)
        mesh.vertices.add(n)
        mesh.vertices.foreach_set("co", np.asarray(points_board, np.float32).ravel())
        for attr in ("af_preview", "af_coverage"):
            mesh.color_attributes.new(attr, "FLOAT_COLOR", "POINT")
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(obj)
    return obj


def set_colors(obj, attr: str, rgb: np.ndarray) -> None:
    obj.data.color_attributes[attr].data.foreach_set("color", _rgba(rgb).ravel())
    obj.data.update()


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
    """Throttles refreshes and remembers what was last shown."""

    def __init__(self):
        self.last_refresh = 0.0
        self.refresh_times: list[float] = []
        self.k = 0

    def due(self, now: float | None = None) -> bool:
        now = time.perf_counter() if now is None else now
        return now - self.last_refresh >= MIN_INTERVAL_S

    def update(self, scene, scan_name: str, points_board: np.ndarray | None, preview: dict,
               force: bool = False) -> bool:
        """Write the payload into Blender; returns True if it refreshed."""
        now = time.perf_counter()
        if not (force or self.due(now)):
            return False
        if "T_board_depth" in preview:
            ensure_frustum(scene, f"{scan_name}_camera", preview["T_board_depth"])
        if points_board is not None and len(points_board):
            obj = None
            colors = preview.get("rho_d", preview.get("colors"))
            if colors is None and "labels" in preview:
                labels = np.asarray(preview["labels"], np.int64)
                self.k = max(self.k, int(labels.max()) + 1 if labels.size else 0)
                colors = cluster_palette(self.k)[np.clip(labels, 0, max(self.k - 1, 0))]
            if colors is not None and len(colors) == len(points_board):
                obj = ensure_preview(scene, f"{scan_name}_preview", points_board)
                set_colors(obj, "af_preview", np.asarray(colors, np.float32))
            if "coverage" in preview and len(preview["coverage"]) == len(points_board):
                obj = obj or ensure_preview(scene, f"{scan_name}_preview", points_board)
                set_colors(obj, "af_coverage", coverage_colors(preview["coverage"]))
        self.refresh_times.append(now)
        self.last_refresh = now
        return True
