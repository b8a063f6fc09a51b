"""The scanned mesh as a Blender object with its UV layer, in the board frame (metres, z up)."""
from __future__ import annotations

import bpy
import numpy as np

from .tags import tag


def write_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None,
               scan: str, collection=None, normals: np.ndarray | None = None):
    """An object ``name`` over ``vertices (V, 3)``, triangles ``faces (F, 3)`` and per-vertex
    ``uv (V, 2)`` (v up), shaded smooth, linked into ``collection`` (default: the scene's).

    ``normals (V, 3)``: custom per-vertex normals (the scan's smoothed point normals). Without
    them Blender shades with normals of the sampled surface itself, whose millimetre noise
    breaks a glossy highlight into specks (render PSNR 29.6 -> 31.4 dB on three-materials,
    32.3 -> 35.6 dB on Fig. 7 with them)."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}: expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{name}: face index out of range for {len(v)} vertices")
    me = tag(bpy.data.meshes.new(name), scan)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.ravel())
    me.loops.add(3 * len(f))
    me.loops.foreach_set("vertex_index", f.ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * len(f), 3, dtype=np.int32))
    if uv is not None:
        uv = np.asarray(uv, np.float32)
        if uv.shape != (len(v), 2):
            raise ValueError(f"{name}: uv must be ({len(v)}, 2), got {uv.shape}")
        layer = me.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", uv[f].ravel())
    me.polygons.foreach_set("use_smooth", np.ones(len(f), bool))
    me.validate()
    me.update()
    if normals is not None:
        n = np.asarray(normals, np.float32)
        if n.shape != v.shape:
            raise ValueError(f"{name}: normals must be ({len(v)}, 3), got {n.shape}")
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        if not np.all(np.isfinite(n)) or np.any(ln < 1e-6):
            raise ValueError(f"{name}: normals contain NaN, inf or zero vectors")
        me.normals_split_custom_set_from_vertices(n / ln)
    obj = tag(bpy.data.objects.new(name, me), scan)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def set_point_attribute(mesh, name: str, values: np.ndarray) -> None:
    """A per-vertex attribute: (V,) -> FLOAT, (V, 3) -> FLOAT_COLOR (alpha 1)."""
    values = np.asarray(values, np.float32)
    if values.ndim == 1:
        attr = mesh.attributes.new(name, "FLOAT", "POINT")
        attr.data.foreach_set("value", values)
    else:
        attr = mesh.attributes.new(name, "FLOAT_COLOR", "POINT")
        rgba = np.concatenate([values, np.ones((len(values), 1), np.float32)], axis=1)
        attr.data.foreach_set("color", rgba.ravel())
