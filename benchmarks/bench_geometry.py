"""Tracking + integration speed at 640x480 (KinectFusion, open3d VoxelBlockGrid + jax ICP).

Renders a short orbit of the Stanford bunny on the marker board (ray-cast stand-in
scene of the tests), then times track() and integrate() per frame after a warm-up,
and the pieces of a frame: model ray-cast, ICP, integration. Also times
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

from appfusion.core.geometry.fusion import FusionParams, KinectFusion  # noqa: E402
from appfusion.core.geometry.icp import icp_point_to_plane  # noqa: E402
from appfusion.core.geometry.registration import project_visible  # noqa: E402
from test_geometry_scene import K_DEPTH, Scene, bunny_vertices_faces, orbit, render_depth  # noqa: E402


def main(n: int = 40) -> None:
    v, f = bunny_vertices_faces(ROOT.parent / "shared" / "data" / "meshes")
    sc = Scene(meshes=[(v, f, (0.6, 0.6, 0.6))]).build()
    poses = orbit(300, 0.6, 40, target=(0, 0, 0.06))[:n]
    rng = np.random.default_rng(0)
    depths = [render_depth(sc, T, 0.002, rng) for T in poses]
    kf = KinectFusion(K_DEPTH, (480, 640), FusionParams(), poses[0])
    t_track, t_int, t_ray, t_icp = [], [], [], []
    for k, d in enumerate(depths):
        t0 = time.perf_counter()
        kf.track(d)
        t1 = time.perf_counter()
        kf.integrate(d)
        t2 = time.perf_counter()
        if k >= 3:   # after jit compilation and a few integrations
            t_track.append(t1 - t0)
            t_int.append(t2 - t1)
            s = kf.p.track_scale
            Ks = K_DEPTH.copy()
            Ks[:2] /= s
            t3 = time.perf_counter()
            md = kf.raycast(kf.T_world_cam, Ks, (480 // s, 640 // s))
            t4 = time.perf_counter()
            icp_point_to_plane(d[::s, ::s], md, Ks, np.eye(4), kf.p.iterations)
            t5 = time.perf_counter()
            t_ray.append(t4 - t3)
            t_icp.append(t5 - t4)
    med = lambda x: 1000 * float(np.median(x))  # noqa: E731
    per = med(np.add(t_track, t_int))
    print(f"frames timed: {len(t_track)} (640x480, voxel {kf.p.voxel_m * 1000:.0f} mm, track scale 1/{kf.p.track_scale})")
    print(f"track median {med(t_track):.1f} ms  (ray-cast {med(t_ray):.1f} ms + ICP {med(t_icp):.1f} ms)")
    print(f"integrate median {med(t_int):.1f} ms")
    print(f"tracking + integration: {per:.1f} ms/frame = {1000 / per:.1f} fps")
    dirs = rng.normal(size=(100_000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    P = (dirs * 0.08 + [0, 0, 0.1]).astype(np.float32)
    ts = []
    for _ in range(20):
        t0 = time.perf_counter()
        project_visible(P, dirs.astype(np.float32), poses[0], K_DEPTH, (480, 640))
        ts.append(time.perf_counter() - t0)
    print(f"project_visible 100k points (z-buffer): median {med(ts):.1f} ms")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 40)
