"""bpy tests for appfusion_addon/writers: mesh, material graph, world, rerun, save, render."""
from __future__ import annotations

import json
import os
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="af-blender-"))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

bpy = pytest.importorskip("bpy")

from appfusion.appfusion_addon.writers.scene import (build_groundtruth_object, configure_cycles,  # noqa: E402
                                                     render_still, save_blend, write_scan)
from appfusion.appfusion_addon.writers.tags import SCAN_KEY, owned  # noqa: E402
from appfusion.core.bake.export import read_obj  # noqa: E402
from appfusion.core.bake.stage import run_finalize  # noqa: E402
from appfusion.core.exr import read_exr, write_exr  # noqa: E402
from appfusion.core.session import Settings, StageContext  # noqa: E402

from test_bake_core import _ctx, _run  # noqa: E402


@pytest.fixture(scope="module")
def asset_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("asset")
    ctx, _, _ = _ctx(tmp, n=2000)
    res, _ = _run(ctx)
    env = np.zeros((16, 32, 3), np.float32)
    env[:8] = 1.0  # bright sky above, dark below
    write_exr(tmp / "asset" / "environment.exr", env)
    return tmp / "asset"


@pytest.fixture(autouse=True)
def empty_file():
    bpy.ops.wm.read_homefile(use_empty=True)


def _linked_image(bsdf, socket):
    links = bsdf.inputs[socket].links
    assert links, f"{socket} is not connected"
    node = links[0].from_node
    assert node.bl_idname == "ShaderNodeTexImage"
    return node.image


def test_write_scan_builds_mesh_material_world(asset_dir):
    scan = write_scan("pot", asset_dir)
    me = scan.mesh.data
    v, f = len(me.vertices), len(me.polygons)
    assert f > 3000 and len(me.uv_layers) == 1 and len(me.uv_layers[0].data) == 3 * f
    uv = np.zeros(6 * f, np.float32)
    me.uv_layers[0].data.foreach_get("uv", uv)
    assert 0 <= uv.min() and uv.max() <= 1
    assert scan.mesh.users_collection[0].name == "pot"
    # The mesh shades with the OBJ's point normals, not those of its noisy faces.
    assert me.has_custom_normals
    corner = np.zeros(9 * f, np.float32)
    me.corner_normals.foreach_get("vector", corner)
    loops = np.zeros(3 * f, np.int32)
    me.loops.foreach_get("vertex_index", loops)
    obj_n = read_obj(asset_dir / "mesh.obj")[3]
    np.testing.assert_allclose(corner.reshape(-1, 3), obj_n[loops], atol=2e-3)
    bsdf = next(n for n in scan.material.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    assert bsdf.distribution == "GGX"
    assert scan.material.node_tree.nodes["Material Output"].inputs["Surface"].links[0].from_node == bsdf
    expect = {"Base Color": ("albedo.exr", "Linear Rec.709"), "Roughness": ("roughness.exr", "Non-Color"),
              "Specular IOR Level": ("specular_level.exr", "Non-Color"),
              "Specular Tint": ("specular_tint.exr", "Non-Color")}
    for socket, (file, space) in expect.items():
        img = _linked_image(bsdf, socket)
        assert os.path.basename(img.filepath) == file
        assert img.colorspace_settings.name == space and not img.use_half_precision
    assert bsdf.inputs["IOR"].default_value == pytest.approx(1.5)
    # Image pixels equal the EXR (bottom-up in Blender).
    img = _linked_image(bsdf, "Roughness")
    px = np.zeros(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    ref = read_exr(asset_dir / "roughness.exr")
    np.testing.assert_allclose(px.reshape(img.size[1], img.size[0], 4)[::-1, :, 0], ref, atol=1e-6)
    # World: Generated -> Mapping (1, -1, 1) -> Environment -> Background -> Output.
    assert bpy.context.scene.world == scan.world
    nodes = scan.world.node_tree.nodes
    mapping = next(n for n in nodes if n.bl_idname == "ShaderNodeMapping")
    assert tuple(mapping.inputs["Scale"].default_value) == (1.0, -1.0, 1.0)
    assert mapping.inputs["Vector"].links[0].from_socket.name == "Generated"
    env = next(n for n in nodes if n.bl_idname == "ShaderNodeTexEnvironment")
    assert env.inputs["Vector"].links[0].from_node == mapping and env.image.filepath.endswith("environment.exr")
    assert bpy.context.scene.camera == scan.camera and scan.camera.parent == scan.turntable
    bpy.context.scene.frame_set(13)
    assert scan.turntable.rotation_euler.z == pytest.approx(2 * np.pi * 12 / 48, rel=1e-4)


def test_rerun_replaces_only_the_scans_own_data(asset_dir):
    user = bpy.data.objects.new("UserThing", bpy.data.meshes.new("UserThing"))
    bpy.context.scene.collection.objects.link(user)
    user_world = bpy.data.worlds.new("UserWorld")
    write_scan("pot", asset_dir)
    n_first = len(owned("pot"))
    other = write_scan("vase", asset_dir, set_world=False)
    write_scan("pot", asset_dir)
    assert len(owned("pot")) == n_first
    assert bpy.data.objects.get("UserThing") == user and bpy.data.worlds.get("UserWorld") == user_world
    assert user.name in bpy.context.scene.collection.objects
    assert other.mesh.name in bpy.data.objects and other.mesh.get(SCAN_KEY) == "vase"
    assert sum(1 for o in bpy.data.objects if o.get(SCAN_KEY) == "pot") == 3  # mesh, camera, turntable


def test_save_blend_atomically_and_reopen(asset_dir, tmp_path):
    write_scan("pot", asset_dir)
    path = save_blend(tmp_path / "scene.blend")
    assert path.is_file() and not list(tmp_path.glob("*.tmp*"))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    mat = bpy.data.materials["pot_material"]
    bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    assert os.path.basename(_linked_image(bsdf, "Roughness").filepath) == "roughness.exr"
    with pytest.raises(OSError, match="could not save"):
        save_blend(tmp_path / "no-such-dir" / "scene.blend")
    assert not (tmp_path / "no-such-dir").exists()


def test_camera_frames_the_scan_from_outside(asset_dir):
    import bpy

    scan = write_scan("pot", asset_dir)
    bpy.context.view_layer.update()
    v = np.array([scan.mesh.matrix_world @ p.co for p in scan.mesh.data.vertices])
    centre, radius = v.mean(0), np.linalg.norm(v - v.mean(0), axis=1).max()
    cam = np.array(scan.camera.matrix_world.translation)
    assert np.linalg.norm(cam - centre) > 2 * radius, "the camera must sit outside the object"
    forward = -np.array(scan.camera.matrix_world.to_3x3().col[2])
    to_obj = (centre - cam) / np.linalg.norm(centre - cam)
    assert forward @ to_obj > 0.99, "the camera must look at the object"


def test_render_png_tiny(asset_dir, tmp_path):
    write_scan("pot", asset_dir)
    configure_cycles((32, 32), samples=4)
    out = render_still(tmp_path / "render.png")
    assert out.is_file() and out.stat().st_size > 100


def test_groundtruth_object_from_npz(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    np.savez(tmp_path / "object.npz", vertices=v, faces=f, rho_d=np.full((4, 3), 0.5),
             rho_s=np.array([[0.05] * 3, [0.05] * 3, [0, 0, 0], [0, 0, 0]]), alpha=np.array([0.1, 0.1, 0, 0]),
             cluster=np.array([0, 0, 1, 1]))
    (tmp_path / "materials.json").write_text(json.dumps([{"model": "ward", "alpha": 0.1, "rho_s": [0.05] * 3},
                                                        {"model": "lambertian", "rho_s": [0, 0, 0]}]))
    obj = build_groundtruth_object("truth", tmp_path)
    me = obj.data
    rough = np.zeros(4, np.float32)
    me.attributes["gt_roughness"].data.foreach_get("value", rough)
    assert rough[0] == pytest.approx(np.sqrt(0.1), rel=0.05) and rough[3] == 1.0
    level = np.zeros(4, np.float32)
    me.attributes["gt_specular_level"].data.foreach_get("value", level)
    assert level[0] > 0 and level[2] == 0
    bsdf = next(n for n in obj.active_material.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    src = bsdf.inputs["Roughness"].links[0].from_node
    assert src.bl_idname == "ShaderNodeAttribute" and src.attribute_name == "gt_roughness"
    (tmp_path / "materials.json").write_text(json.dumps([{"model": "mystery"}, {"model": "lambertian"}]))
    with pytest.raises(ValueError, match="unknown model"):
        build_groundtruth_object("truth", tmp_path)
