"""Principled BSDF materials driven by the asset's EXR maps (blender-addon-notes.md §4).

Image Texture -> Principled BSDF: Base Color <- albedo.exr (ρd), Roughness <- roughness.exr (mapped Ward α),
Specular IOR Level <- specular_level.exr and Specular Tint <- specular_tint.exr (from ρs;
IOR stays 1.5, see core/bake/roughness_map.py). Colour maps stay Linear Rec.709; data
maps are Non-Color; every map is sampled at full float precision.
"""
from __future__ import annotations

from pathlib import Path

import bpy

from ...core.bake.export import MAP_FILES
from ...core.bake.roughness_map import IOR_BASE
from .tags import tag

# Principled input socket <- (map names to try in order, is a data map)
IMAGE_INPUTS = {
    "Base Color": (("albedo",), False),
    "Roughness": (("roughness",), True),
    "Specular IOR Level": (("specular_level",), True),
    "Specular Tint": (("specular_tint",), True),
}


def load_image(path: str | Path, name: str, scan: str, data: bool):
    """An image datablock for an EXR at full float precision; Non-Color when ``data``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: map file missing")
    img = tag(bpy.data.images.load(str(path), check_existing=False), scan)
    img.name = name
    img.colorspace_settings.name = "Non-Color" if data else "Linear Rec.709"
    img.use_half_precision = False
    img.alpha_mode = "NONE"
    return img


def new_principled(name: str, scan: str):
    """A material whose tree holds one Principled BSDF (GGX, the fitted lobe) -> Material Output."""
    mat = tag(bpy.data.materials.new(name), scan)
    tree = mat.node_tree
    if tree is None:  # before 5.0 a new material had no tree until use_nodes was set
        mat.use_nodes = True
        tree = mat.node_tree
    bsdf = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if bsdf is None:
        bsdf = tree.nodes.new("ShaderNodeBsdfPrincipled")
        out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    # Single-scattering GGX is the lobe the Ward fit was made against.
    bsdf.distribution = "GGX"
    bsdf.inputs["IOR"].default_value = IOR_BASE
    return mat, bsdf


def write_material(name: str, asset_dir: str | Path, scan: str):
    """The scan's material from the maps in ``asset_dir``; inputs whose maps are absent
    (a scan without RGB has no colour maps) keep Principled's defaults."""
    asset_dir = Path(asset_dir)
    mat, bsdf = new_principled(name, scan)
    tree = mat.node_tree
    y = 300
    for socket, (maps, data) in IMAGE_INPUTS.items():
        path = next((asset_dir / MAP_FILES[m] for m in maps if (asset_dir / MAP_FILES[m]).is_file()), None)
        if path is None:
            continue
        node = tree.nodes.new("ShaderNodeTexImage")
        node.name = node.label = socket
        node.image = load_image(path, f"{name}_{path.stem}", scan, data)
        node.interpolation = "Linear"
        node.extension = "EXTEND"  # never wrap a chart's dilated border onto the far side
        node.location = (bsdf.location.x - 400, y)
        y -= 280
        tree.links.new(node.outputs["Color"], bsdf.inputs[socket])
    return mat


def write_attribute_material(name: str, scan: str, attributes: dict[str, str]):
    """A material whose Principled inputs read per-vertex attributes: {socket: attribute}."""
    mat, bsdf = new_principled(name, scan)
    tree = mat.node_tree
    for i, (socket, attr_name) in enumerate(attributes.items()):
        node = tree.nodes.new("ShaderNodeAttribute")
        node.attribute_type = "GEOMETRY"
        node.attribute_name = attr_name
        node.location = (bsdf.location.x - 300, 300 - 200 * i)
        out = "Color" if bsdf.inputs[socket].type == "RGBA" else "Fac"
        tree.links.new(node.outputs[out], bsdf.inputs[socket])
    return mat
