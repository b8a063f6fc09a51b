"""The World from the captured environment (equirectangular, board frame).

The recording's equirect runs azimuth from +x toward +y, Blender's the other way; a
Mapping node with scale (1, -1, 1) on Generated coordinates mirrors y so the two agree
(recording-format.md, groundtruth/environment.exr).
"""
from __future__ import annotations

from pathlib import Path

import bpy

from .material import load_image
from .tags import tag


def write_world(name: str, env_path: str | Path, scan: str, strength: float = 1.0):
    world = tag(bpy.data.worlds.new(name), scan)
    if world.node_tree is None:
        world.use_nodes = True
    tree = world.node_tree
    tree.nodes.clear()
    coords = tree.nodes.new("ShaderNodeTexCoord")
    mapping = tree.nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (1.0, -1.0, 1.0)
    env = tree.nodes.new("ShaderNodeTexEnvironment")
    env.image = load_image(env_path, f"{name}_environment", scan, data=False)
    env.interpolation = "Linear"
    bg = tree.nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = float(strength)
    out = tree.nodes.new("ShaderNodeOutputWorld")
    for i, n in enumerate((coords, mapping, env, bg, out)):
        n.location = (-1000 + 250 * i, 0)
    tree.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    tree.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    tree.links.new(env.outputs["Color"], bg.inputs["Color"])
    tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
    return world
