"""End to end through bake and writers: a baked asset against its own ground truth, in Cycles.

A sphere with known per-point ρd and two Ward clusters is baked from random surface
samples, written to Blender, and rendered at 3 views under an environment never used to
make it; the ground-truth object (same materials as per-vertex Principled inputs) is
rendered with the same cameras and World. The PSNR over the object pins what the
finalize stage and the writers lose on their own (the acceptance target is 30 dB for the
whole pipeline).
"""
from __future__ import annotations

import json
import os
import tempfile
from types import SimpleNamespace

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="af-blender-"))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

bpy = pytest.importorskip("bpy")

from appfusion.appfusion_addon.writers.camera import aim, framing  # noqa: E402
from appfusion.appfusion_addon.writers.scene import (build_groundtruth_object, configure_cycles,  # noqa: E402
                                                     render_still, write_scan)
from appfusion.core.bake.compare import psnr  # noqa: E402
from appfusion.core.bake.stage import run_finalize  # noqa: E402
from appfusion.core.exr import write_exr  # noqa: E402
from appfusion.core.session import Settings, StageContext  # noqa: E402

R = 0.05
ALPHA = np.array([0.1, 0.3])
RHO_S = np.array([[0.05, 0.05, 0.05], [0.08, 0.06, 0.04]])


def rho_d_of(p):
    u = p / R
    return np.stack([0.45 + 0.25 * u[:, 0], 0.35 + 0.2 * u[:, 1], 0.25 + 0.15 * u[:, 2]], 1)


def _rgba(path):
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return np.asarray(f.channels()["RGBA"].pixels, np.float32)


def test_baked_asset_matches_groundtruth_renders(tmp_path):
    import open3d as o3d

    gt_mesh = o3d.geometry.TriangleMesh.create_sphere(R, 32)
    v = np.asarray(gt_mesh.vertices)
    gt = tmp_path / "groundtruth"
    gt.mkdir()
    cl = (v[:, 2] > 0).astype(np.int32)
    np.savez(gt / "object.npz", vertices=v, faces=np.asarray(gt_mesh.triangles), rho_d=rho_d_of(v),
             rho_s=RHO_S[cl], alpha=ALPHA[cl], cluster=cl)
    (gt / "materials.json").write_text(json.dumps([{"model": "ward", "alpha": float(a), "rho_s": list(r)}
                                                   for a, r in zip(ALPHA, RHO_S)]))
    rng = np.random.default_rng(0)
    d = rng.normal(size=(8000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = (R * d).astype(np.float32)
    labels = (p[:, 2] > 0).astype(np.int32)
    results = {"geometry": SimpleNamespace(points_board=p, normals_board=d.astype(np.float32)),
               "reflectance": SimpleNamespace(labels=labels, alpha=ALPHA.astype(np.float32), fit_rms=np.zeros(2)),
               "albedo": SimpleNamespace(rho_d=rho_d_of(p).astype(np.float32), seen_count=np.ones(len(p), np.int32),
                                         rho_s=RHO_S.astype(np.float32))}
    asset = tmp_path / "asset"
    ctx = StageContext("finalize", None, Settings(texture_size=256, options={"finalize": {"output_dir": str(asset)}}),
                       results)
    for _ in run_finalize(ctx):
        pass
    # A novel environment: sky gradient and one small bright lamp.
    h = 64
    el = np.linspace(np.pi / 2, -np.pi / 2, h)[:, None, None]
    az = np.linspace(-np.pi, np.pi, 2 * h)[None, :, None]
    env = np.broadcast_to(0.2 + 0.6 * np.clip(np.sin(el), 0, 1) * np.array([0.8, 0.9, 1.0]), (h, 2 * h, 3)).copy()
    lamp = np.exp(-((el - 0.7) ** 2 + (az - 1.0) ** 2) / 0.02)
    env += 30.0 * lamp * np.array([1.0, 0.95, 0.9])
    write_exr(asset / "environment.exr", env)

    bpy.ops.wm.read_homefile(use_empty=True)
    scan = write_scan("ball", asset)
    truth = build_groundtruth_object("ball_truth", gt, scan="truth")
    configure_cycles((48, 48), samples=32)
    bpy.context.scene.render.film_transparent = True
    scores = []
    for i, (az_deg, el_deg) in enumerate(((-30, 20), (100, 45), (200, -10))):
        aim(scan.camera, framing(np.zeros(3), R, azimuth_deg=az_deg, elevation_deg=el_deg), np.zeros(3))
        imgs = []
        for show in (scan.mesh, truth):
            scan.mesh.hide_render, truth.hide_render = show is not scan.mesh, show is not truth
            imgs.append(_rgba(render_still(tmp_path / f"v{i}.exr", fmt="OPEN_EXR")))
        mask = (imgs[0][..., 3] > 0.99) & (imgs[1][..., 3] > 0.99)
        assert mask.mean() > 0.1
        scores.append(psnr(imgs[0][..., :3], imgs[1][..., :3], mask))
    print("PSNR per view (dB):", [f"{s:.1f}" for s in scores])
    assert min(scores) >= 40.0  # measured 49.5-52.1 dB (8k points, 256^2 maps, 48^2 px at 32 spp)
