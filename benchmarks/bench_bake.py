"""Finalize-stage figures, and the Ward -> Principled mapping study.

    .venv/bin/python benchmarks/bench_bake.py [--points 100000] [--size 2048] [--repeats 1]
    .venv/bin/python benchmarks/bench_bake.py --mapping-study [--px 64]

The first times ball pivoting, UVs, rasterising and baking on random points of a sphere
and prints medians. The second renders a sphere in Cycles with Principled materials made
by several Ward mappings and compares each with the Ward model evaluated numerically
for the same sphere, camera and light (PSNR over the visible disk); docs/asset.md has
the table it printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np


def sphere(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (0.05 * d).astype(np.float32), d.astype(np.float32)


def measure_finalize(n_points: int, size: int, repeats: int) -> dict:
    """Seconds per run of ball pivoting, UVs, rasterising, one RGB map's bake and the whole
    finalize stage (which writes its folder), on random points of a 5 cm sphere."""
    from appfusion.core.bake.bake import bake_vertex_values, rasterize
    from appfusion.core.bake.mesh import ball_pivot
    from appfusion.core.bake.stage import run_finalize
    from appfusion.core.bake.uv import unwrap
    from appfusion.core.session import Settings, StageContext

    p, nrm = sphere(n_points)
    steps = {"ball_pivot": [], "unwrap": [], "rasterize": [], "bake_one_rgb_map": [], "stage_total": []}
    for _ in range(repeats):
        t = time.perf_counter(); m = ball_pivot(p, nrm); steps["ball_pivot"].append(time.perf_counter() - t)
        t = time.perf_counter(); a = unwrap(m.vertices, m.faces, size); steps["unwrap"].append(time.perf_counter() - t)
        t = time.perf_counter(); tm = rasterize(a.uv, a.faces, size); steps["rasterize"].append(time.perf_counter() - t)
        t = time.perf_counter(); bake_vertex_values(tm, a.faces, np.ones((len(a.uv), 3))); steps["bake_one_rgb_map"].append(time.perf_counter() - t)
        labels = (p[:, 2] > 0).astype(np.int32)
        results = {"geometry": SimpleNamespace(points_board=p, normals_board=nrm),
                   "reflectance": SimpleNamespace(labels=labels, alpha=np.array([0.1, 0.3], np.float32), fit_rms=np.zeros(2)),
                   "albedo": SimpleNamespace(rho_d=np.full((n_points, 3), 0.5, np.float32), seen_count=np.ones(n_points, np.int32),
                                             rho_s=np.full((2, 3), 0.05, np.float32))}
        with tempfile.TemporaryDirectory() as tmp:
            ctx = StageContext("finalize", None, Settings(texture_size=size, options={"finalize": {"output_dir": tmp}}), results)
            t = time.perf_counter()
            for _ in run_finalize(ctx):
                pass
            steps["stage_total"].append(time.perf_counter() - t)
    return {"steps": steps, "n_points": n_points, "size": size, "faces": len(m.faces), "charts": a.n_charts,
            "covered": float(tm.covered.mean())}


def bench_finalize(n_points: int, size: int, repeats: int) -> None:
    r = measure_finalize(n_points, size, repeats)
    print(f"finalize at {n_points} points, {size}^2 maps ({r['faces']} faces, {r['charts']} charts, "
          f"{r['covered']:.1%} texels covered), median of {repeats}:")
    for k, v in r["steps"].items():
        print(f"  {k:18s} {np.median(v):7.2f} s")


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    n, size = (10_000, 512) if quick else (100_000, 2048)
    r = measure_finalize(n, size, 1)
    note = f"{n} points, {size}^2 maps, {r['faces']} faces, {r['charts']} charts, one run" \
        + ("; quick: fewer points, smaller maps" if quick else "")
    label = {"ball_pivot": "ball pivoting", "unwrap": "UV unwrap", "rasterize": "atlas rasterise",
             "bake_one_rgb_map": "bake one RGB map", "stage_total": "whole stage (all maps + export)"}
    return [Metric(f"bake: finalize {label[k]}", float(np.median(v)), "s", min=min(v), max=max(v), runs=len(v),
                   note=note)
            for k, v in r["steps"].items()]


# ------------------------------------------------------------------ mapping study

ALPHAS = (0.05, 0.1, 0.2, 0.4)
RHO_D, RHO_S = 0.3, 0.05
SUN_DIR = np.array([0.0, -1.0, 1.0]) / np.sqrt(2.0)  # towards the light: 45° above the view axis
SUN_STRENGTH = np.pi  # irradiance; a white Lambertian sheet facing it reflects radiance 1


def mappings(alpha: float):
    """name -> (roughness, specular_ior_level) for Ward (alpha, RHO_S); the last is this code's."""
    from appfusion.core.bake.roughness_map import F0_BASE, ward_to_principled

    p = ward_to_principled(np.array(alpha), np.full(3, RHO_S))
    notes_level = RHO_S / (2 * F0_BASE)
    return {
        "sqrt(a), F0=rho_s": (np.sqrt(alpha), notes_level),
        "0.95 sqrt(a), F0=rho_s": (0.95 * np.sqrt(alpha), notes_level),
        "(2a^2)^(1/4), F0=rho_s": ((2 * alpha * alpha) ** 0.25, notes_level),
        "sqrt(a), F0=0.55 rho_s": (np.sqrt(alpha), 0.55 * notes_level),
        "fit r, F0=rho_s (ward_to_principled)": (float(p.roughness), float(p.specular_ior_level)),
    }


def _disk_r2(px: int) -> np.ndarray:
    c = (np.arange(px) + 0.5) / px * 2.2 - 1.1
    x, z = np.meshgrid(c, -c)
    return x * x + z * z


def ward_reference(px: int, alpha: float, light: str) -> tuple[np.ndarray, np.ndarray]:
    """The paper's BRDF on a unit sphere seen orthographically along +y: (px, px) image, mask."""
    from appfusion.core.bake.roughness_map import ward_albedo, ward_lobe

    c = (np.arange(px) + 0.5) / px * 2.2 - 1.1
    x, z = np.meshgrid(c, -c)
    r2 = _disk_r2(px)
    mask = r2 < 0.98  # leave the anti-aliased silhouette out
    n = np.stack([x, -np.sqrt(np.maximum(1 - r2, 0)), z], -1)
    wo = np.array([0.0, -1.0, 0.0])
    co = np.clip(n @ wo, 1e-4, 1)
    if light == "sun":
        ci = n @ SUN_DIR
        h = (SUN_DIR + wo) / np.linalg.norm(SUN_DIR + wo)
        ch = np.clip(n @ h, 1e-6, 1)
        tan2 = (1 - ch * ch) / (ch * ch)
        f = RHO_D / np.pi + RHO_S * ward_lobe(alpha, np.maximum(ci, 1e-6), co, tan2)
        img = np.where(ci > 0, f * np.maximum(ci, 0) * SUN_STRENGTH, 0.0)
    else:  # uniform white world: rho_d + rho_s * directional albedo(θo)
        grid_c = np.sqrt((np.arange(12) + 0.5) / 12)
        e = np.interp(co, grid_c, ward_albedo(alpha))
        img = RHO_D + RHO_S * e
    return img, mask


def mapping_study(px: int) -> None:
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="af-blender-"))
    import bpy

    from appfusion.appfusion_addon.writers.material import new_principled
    from appfusion.appfusion_addon.writers.scene import configure_cycles, render_still
    from appfusion.core.bake.compare import psnr
    from appfusion.core.exr import read_exr

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=256, radius=1.0, ring_count=128)
    ball = bpy.context.object
    bpy.ops.object.shade_smooth()
    cam_data = bpy.data.cameras.new("cam")
    cam_data.type, cam_data.ortho_scale = "ORTHO", 2.2
    cam = bpy.data.objects.new("cam", cam_data)
    cam.location, cam.rotation_euler = (0, -5, 0), (np.pi / 2, 0, 0)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy, sun_data.angle = SUN_STRENGTH, 0.0
    sun = bpy.data.objects.new("sun", sun_data)
    sun.rotation_euler = (np.pi / 4, 0, 0)  # local -z (the light's travel) becomes -SUN_DIR
    world = bpy.data.worlds.new("white")
    bpy.context.scene.world = world
    bg = world.node_tree.nodes["Background"]
    bpy.context.scene.cycles.filter_width = 0.01
    tmp = tempfile.mkdtemp(prefix="af-study-")
    rows, frontal = {}, {}
    t0 = time.perf_counter()
    for light in ("sun", "world"):
        if light == "sun":
            bpy.context.scene.collection.objects.link(sun)
            bg.inputs["Strength"].default_value = 0.0
            configure_cycles((px, px), samples=16)
        else:
            bpy.context.scene.collection.objects.unlink(sun)
            bg.inputs["Color"].default_value = (1, 1, 1, 1)
            bg.inputs["Strength"].default_value = 1.0
            configure_cycles((px, px), samples=512)
        bpy.context.scene.cycles.filter_width = 0.01
        for alpha in ALPHAS:
            ref, mask = ward_reference(px, alpha, light)
            cos_o = np.sqrt(np.clip(1 - _disk_r2(px), 0, 1))
            for name, (rough, level) in mappings(alpha).items():
                ball.data.materials.clear()
                mat, bsdf = new_principled(f"m_{name}", "study")
                bsdf.inputs["Base Color"].default_value = (RHO_D,) * 3 + (1.0,)
                bsdf.inputs["Roughness"].default_value = rough
                bsdf.inputs["Specular IOR Level"].default_value = level
                ball.data.materials.append(mat)
                img = read_exr(render_still(os.path.join(tmp, "r.exr"), fmt="OPEN_EXR"))[..., 0]
                rows.setdefault(name, {})[(light, alpha)] = psnr(img, ref, mask)
                frontal.setdefault(name, {})[(light, alpha)] = psnr(img, ref, mask & (cos_o >= 0.5))
                bpy.data.materials.remove(mat)
    print(f"Principled (Cycles {px}^2) vs Ward reference, PSNR dB; rho_d={RHO_D}, rho_s={RHO_S}; "
          f"{time.perf_counter() - t0:.0f} s")
    cols = [(l, a) for l in ("sun", "world") for a in ALPHAS]
    for title, table in (("whole disk (cos θo > 0.14)", rows), ("frontal disk (cos θo >= 0.5)", frontal)):
        print(f"\n{title}\n| mapping | " + " | ".join(f"{l} a={a}" for l, a in cols) + " | mean |")
        print("|---|" + "---|" * (len(cols) + 1))
        for name, r in table.items():
            vals = [r[c] for c in cols]
            print(f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals) + f" | {np.mean(vals):.1f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--mapping-study", action="store_true")
    ap.add_argument("--px", type=int, default=64)
    a = ap.parse_args(argv)
    if a.mapping_study:
        mapping_study(a.px)
    else:
        bench_finalize(a.points, a.size, a.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
