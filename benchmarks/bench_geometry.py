"""Tracking + integration speed at 640x480 (KinectFusion, open3d VoxelBlockGrid + jax ICP).

Renders a short orbit of the Stanford bunny on the marker board (ray-cast stand-in
scene of the tests) with depth and IR, then times the product's path per frame after a
warm-up, with the tracking settings the stages use when the board is in view (``track_sequence``: circle detection, ray anchors, track, integrate), and the
pieces of a frame: circle detection, model ray-cast, ICP, integration. Also times
project_visible at 100k points. Prints medians.

    .venv/bin/python benchmarks/bench_geometry.py [n_frames]
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from appfusion.core.geometry.fusion import OBJECT_FUSION, KinectFusion, fusion_params  # noqa: E402
from appfusion.core.geometry.icp import icp_point_to_plane  # noqa: E402
from appfusion.core.geometry.markers import detect_circles  # noqa: E402
from appfusion.core.geometry.registration import project_visible  # noqa: E402
from appfusion.core.geometry.tracking import track_sequence  # noqa: E402
from test_geometry_scene import (K_DEPTH, Scene, SceneSource, bunny_vertices_faces, depth_mm, meta,  # noqa: E402
                                 orbit, render_depth, render_ir)


def _pipeline_s(shots: list) -> list[float]:
    """Seconds per frame of ``track_sequence`` over the shots, frames 4.. (after compilation)."""
    gen = track_sequence(SceneSource(meta(), shots), "geometry", ("geometry",), ("geometry",),
                         fusion_params(OBJECT_FUSION, board_in_view=True))
    ticks = []
    try:
        while True:
            p = next(gen)
            if p.preview:   # one per depth frame
                ticks.append(time.perf_counter())
    except StopIteration:
        pass
    return list(np.diff(ticks)[3:])


def measure(n: int = 40, proj_repeats: int = 20) -> dict:
    """Seconds per frame (frames 4..n) of the whole tracking path, and of its pieces (circle
    detection, track, integrate, model ray-cast, ICP), and of ``proj_repeats``
    project_visible calls at 100k points; plus the fusion parameters."""
    v, f = bunny_vertices_faces(ROOT.parent / "shared" / "data" / "meshes")
    sc = Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()
    poses = orbit(300, 0.6, 40, target=(0, 0, 0.06))[:n]
    rng = np.random.default_rng(0)
    depths = [render_depth(sc, T, 0.002, rng) for T in poses]
    irs = [render_ir(sc, T) for T in poses]
    r = {"pipeline": _pipeline_s([("geometry", k / 30, {"depth": depth_mm(d), "ir": ir})
                                  for k, (d, ir) in enumerate(zip(depths, irs))])}
    kf = KinectFusion(K_DEPTH, (480, 640), fusion_params(OBJECT_FUSION, board_in_view=True), poses[0])
    r.update({"detect": [], "track": [], "integrate": [], "raycast": [], "icp": [], "project": [], "params": kf.p})
    for k, d in enumerate(depths):
        t0 = time.perf_counter()
        kf.track(d)
        t1 = time.perf_counter()
        kf.integrate(d)
        t2 = time.perf_counter()
        if k >= 3:   # after jit compilation and a few integrations
            r["track"].append(t1 - t0)
            r["integrate"].append(t2 - t1)
            s = kf.p.track_scale
            Ks = K_DEPTH.copy()
            Ks[:2] /= s
            t3 = time.perf_counter()
            md = kf.raycast(kf.T_world_cam, Ks, (480 // s, 640 // s))
            t4 = time.perf_counter()
            icp_point_to_plane(d[::s, ::s], md, Ks, np.eye(4), kf.p.iterations)
            t5 = time.perf_counter()
            detect_circles(irs[k])
            t6 = time.perf_counter()
            r["raycast"].append(t4 - t3)
            r["icp"].append(t5 - t4)
            r["detect"].append(t6 - t5)
    dirs = rng.normal(size=(100_000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    P = (dirs * 0.08 + [0, 0, 0.1]).astype(np.float32)
    for _ in range(proj_repeats):
        t0 = time.perf_counter()
        project_visible(P, dirs.astype(np.float32), poses[0], K_DEPTH, (480, 640))
        r["project"].append(time.perf_counter() - t0)
    return r


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    r = measure(12 if quick else 40, 5 if quick else 20)
    note = "quick: 9 frames timed" if quick else ""
    ms = lambda x: [1000 * t for t in x]  # noqa: E731
    M = lambda name, v, **kw: Metric(name, float(np.median(v)), kw.pop("unit", "ms"), min=min(v), max=max(v),  # noqa: E731
                                     runs=len(v), **kw)
    fps = [1 / t for t in r["pipeline"]]
    p = r["params"]
    return [M("geometry: tracking + integration at 640x480", fps, unit="fps", target=">= 30",
              paper="7-16 (whole system, 4-core i7-3770K); sensor 30", note=note + (", " if note else "")
              + "with circle detection and anchors",
              extra={"voxel_mm": p.voxel_m * 1000, "track_scale": p.track_scale}),
            M("geometry: circle detection per frame", ms(r["detect"]), note=note),
            M("geometry: track per frame", ms(r["track"]), note=note),
            M("geometry: model ray-cast per frame", ms(r["raycast"]), note=note),
            M("geometry: ICP per frame", ms(r["icp"]), note=note, extra={"iterations": str(p.iterations)}),
            M("geometry: integrate per frame", ms(r["integrate"]), note=note),
            M("geometry: project_visible at 100k points", ms(r["project"]), note=note)]


def main(n: int = 40) -> None:
    r = measure(n)
    p = r["params"]
    med = lambda x: 1000 * float(np.median(x))  # noqa: E731
    per = med(r["pipeline"])
    print(f"frames timed: {len(r['track'])} (640x480, voxel {p.voxel_m * 1000:.0f} mm, track scale 1/{p.track_scale})")
    print(f"circle detection median {med(r['detect']):.1f} ms")
    print(f"track median {med(r['track']):.1f} ms  (ray-cast {med(r['raycast']):.1f} ms + ICP {med(r['icp']):.1f} ms)")
    print(f"integrate median {med(r['integrate']):.1f} ms")
    print(f"tracking + integration (the whole path, with anchors): {per:.1f} ms/frame = {1000 / per:.1f} fps")
    print(f"project_visible 100k points (z-buffer): median {med(r['project']):.1f} ms")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 40)
