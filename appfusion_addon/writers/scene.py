"""Write a scan's asset folder into the open Blender file, save it, render a preview.

``write_scan`` builds, all named for the scan and tagged with it: a collection holding
the mesh object with its material, a preview camera on a turntable and, when the folder
has ``environment.exr``, a World (assigned to the scene). Re-running first removes only
what carries the scan's tag. ``build_groundtruth_object`` makes the virtual Kinect's true
object with its true materials as Principled BSDF, for render comparisons.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from ...core.bake.export import read_obj
from ...core.bake.roughness_map import F0_BASE, ward_to_principled
from ...core.exr import DiskFullError, atomic_write, read_exr
from .camera import framing, look_at_camera, write_turntable
from .material import write_attribute_material, write_material
from .mesh import set_point_attribute, write_mesh
from .tags import remove_scan, tag
from .world import write_world


@dataclass
class ScanObjects:
    collection: object
    mesh: object
    material: object
    camera: object
    turntable: object
    world: object | None


def write_scan(scan: str, asset_dir: str | Path, set_world: bool = True, frames: int = 48) -> ScanObjects:
    """Build (or rebuild) the scan ``scan`` from ``asset_dir`` (the finalize stage's folder)."""
    if not scan or not isinstance(scan, str):
        raise ValueError(f"scan name must be a non-empty string, got {scan!r}")
    asset_dir = Path(asset_dir)
    vertices, faces, uv, normals = read_obj(asset_dir / "mesh.obj")
    remove_scan(scan)
    coll = tag(bpy.data.collections.new(scan), scan)
    bpy.context.scene.collection.children.link(coll)
    obj = write_mesh(f"{scan}", vertices, faces, uv, scan, coll, normals=normals)
    mat = write_material(f"{scan}_material", asset_dir, scan)
    obj.data.materials.append(mat)
    center, radius = _bounds(vertices)
    cam = look_at_camera(f"{scan}_camera", scan, framing(center, radius), center, collection=coll)
    pivot = write_turntable(f"{scan}_turntable", scan, cam, center, frames, coll)
    bpy.context.scene.camera = cam
    world = None
    env = asset_dir / "environment.exr"
    if set_world and env.is_file():
        world = write_world(f"{scan}_world", env, scan)
        bpy.context.scene.world = world
    return ScanObjects(coll, obj, mat, cam, pivot, world)


def _bounds(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    center = 0.5 * (lo + hi)
    return center, float(np.linalg.norm(vertices - center, axis=1).max())


def save_blend(path: str | Path) -> Path:
    """Save the open file as ``path``: written beside it, then renamed (``atomic_write``), so
    a failure never leaves a half-written .blend under the final name; a full disk raises
    DiskFullError naming ``path``. Map paths are stored relative to the file."""
    path = Path(path).resolve()
    try:
        with atomic_write(path, ".tmp.blend") as tmp:
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False,
                                        relative_remap=True, compress=False)
            check_complete(tmp)
    except DiskFullError:
        raise
    except Exception as e:
        raise OSError(f"{path}: could not save the .blend ({e})") from e
    return path


def configure_cycles(size: tuple[int, int] = (512, 512), samples: int = 64, threads: int = 0) -> None:
    """Cycles on the CPU, linear Standard view (no tone curve), no denoiser."""
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(samples)
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = int(size[0]), int(size[1])
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    if threads:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = int(threads)


def render_still(path: str | Path, fmt: str = "PNG") -> Path:
    """Render the scene camera to ``path`` (PNG, or OPEN_EXR 32-bit linear), atomically."""
    path = Path(path).resolve()
    scene = bpy.context.scene
    if scene.camera is None:
        raise ValueError("render: the scene has no camera")
    settings = scene.render.image_settings
    settings.file_format = fmt
    if fmt == "OPEN_EXR":
        settings.color_depth = "32"
    with atomic_write(path, ".tmp" + path.suffix) as tmp:
        scene.render.filepath = str(tmp)
        bpy.ops.render.render(write_still=True)
        check_complete(tmp)
    return path


def check_complete(path: Path) -> None:
    """Raise OSError when the file Blender wrote at ``path`` stops short: on a full disk
    Blender 5.0 saves a truncated render and reports success. A PNG ends with its IEND
    chunk, an uncompressed .blend with its ENDB block, an EXR reads back."""
    path = Path(path)
    if not path.is_file():
        return   # atomic_write reports a missing file
    if path.suffix == ".exr":
        try:
            read_exr(path)
        except ValueError as e:
            raise OSError(f"{path}: Blender wrote an incomplete image ({e})") from e
        return
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 64))
        tail = f.read()
    mark = {".png": b"IEND\xaeB`\x82", ".blend": b"ENDB"}.get(path.suffix)
    if mark is not None and mark not in tail:
        raise OSError(f"{path}: Blender wrote an incomplete file ({path.stat().st_size} bytes, no end marker)")


def build_groundtruth_object(name: str, groundtruth_dir: str | Path, scan: str | None = None):
    """The virtual Kinect's true object (``object.npz`` + ``materials.json``) with its true
    materials as Principled BSDF, through the same Ward mapping as the scan's material.

    Per-vertex attributes feed the Principled inputs, so no UVs or textures are involved.
    """
    gt = Path(groundtruth_dir)
    scan = scan or name
    npz, mats = gt / "object.npz", gt / "materials.json"
    for p in (npz, mats):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: ground-truth file missing")
    with np.load(npz) as z:
        obj_data = {k: z[k] for k in z.files}
    materials = json.loads(mats.read_text())
    v, f = obj_data["vertices"], obj_data["faces"]
    cluster = np.asarray(obj_data["cluster"], np.int64)
    rho_d = np.asarray(obj_data["rho_d"], np.float64)
    rough, level, tint = np.zeros(len(v)), np.zeros(len(v)), np.ones((len(v), 3))
    for k, m in enumerate(materials):
        sel = cluster == k
        model = m.get("model")
        if model == "ward":
            p = ward_to_principled(np.asarray(obj_data["alpha"])[sel], np.asarray(obj_data["rho_s"])[sel])
            rough[sel], level[sel], tint[sel] = p.roughness, p.specular_ior_level, p.specular_tint
        elif model == "principled-ggx":
            rough[sel] = float(m["roughness"])
            rs = np.asarray(m.get("rho_s", [F0_BASE] * 3), np.float64)
            level[sel] = rs.max() / (2.0 * F0_BASE)
            tint[sel] = rs / rs.max() if rs.max() > 0 else 1.0
        elif model == "lambertian":
            rough[sel], level[sel] = 1.0, 0.0
        else:
            raise ValueError(f"{mats}: cluster {k} has unknown model {model!r}")
    remove_scan(scan)
    obj = write_mesh(name, v, f, None, scan)
    me = obj.data
    set_point_attribute(me, "gt_base_color", rho_d)
    set_point_attribute(me, "gt_roughness", rough)
    set_point_attribute(me, "gt_specular_level", level)
    set_point_attribute(me, "gt_specular_tint", tint)
    mat = write_attribute_material(f"{name}_material", scan, {
        "Base Color": "gt_base_color", "Roughness": "gt_roughness",
        "Specular IOR Level": "gt_specular_level", "Specular Tint": "gt_specular_tint"})
    me.materials.append(mat)
    return obj

