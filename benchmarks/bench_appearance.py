"""Per-frame cost of the albedo stage at 100,000 points and 640x480, and (--sim) its
accuracy on a virtual Kinect session for each integrator.

Timing: a 14 cm sphere of N points on the board, seen from 0.6 m and 50 degrees up with
the board's four white circles in view, a ray-cast depth frame and a GRBG frame; one frame
of pass 1 (demosaic, calibration, registration, histogram update), and pass 2 as the stage
runs it: per frame the same registration, then :func:`rho_s_draw` (the draw of the stage's
per-frame sample budget, and of 4096, and their S) and :func:`add_rho_s` (the sums). The
stage adds each frame's sums one frame late, so S computes while the next frame registers;
the pass-2 frame is the time per frame of a run of frames in that order. Its parts alone
(registration, then draw + S + sums waited for) are printed beside it. Medians over
repeats.

    .venv/bin/python benchmarks/bench_appearance.py [--points 100000] [--sim] [--sim-frames 120]
"""
from __future__ import annotations

import argparse
import itertools
import time
import types

import numpy as np

from appfusion.core.appearance.rho_d import RhoDHistogram
from appfusion.core.appearance.rho_s import RhoSSums
from appfusion.core.appearance.stage import (DRAW_FILL, RHO_S_SAMPLES, _Frames, add_rho_s, even_rates, rho_s_draw,
                                             run_albedo)
from appfusion.core.frames import Frame
from appfusion.core.recording.writer import default_meta
from appfusion.core.session import Settings, StageContext
from appfusion.core.shading.integrator import make_integrator
from appfusion.core.shading.procedural_env import office

C = np.array([0.0, 0.0, 0.07])
# Frames in each timed run of pass 2: the first frame's registration and the last one's S
# have nothing to overlap with, so a short run reads slow (3 frames: about 1.5 ms more).
PASS2_RUN = 10
R_SPHERE = 0.07


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_board_cam (4, 4) of a camera at eye looking at target (x right, y down, z ahead)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def _ray_cast(T_board_cam: np.ndarray, K: np.ndarray, shape: tuple[int, int], markers: dict):
    """Depth along z (H, W) in metres of the sphere on the board plane z = 0, seen by a camera,
    and whether each pixel sees a board circle (H, W) bool."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    R, o = T_board_cam[:3, :3], T_board_cam[:3, 3]
    d_board = d @ R.T                                   # rays in the board frame, z component 1 in the camera
    oc = o - C
    b = d_board @ oc
    a = (d_board ** 2).sum(-1)
    disc = b * b - a * (oc @ oc - R_SPHERE * R_SPHERE)
    t_sphere = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    t_plane = np.where(d_board[..., 2] < 0, -o[2] / np.where(d_board[..., 2] < 0, d_board[..., 2], -1), np.inf)
    hit = o + t_plane[..., None] * d_board
    centres = np.asarray(markers["centers_m"], np.float64)
    on_circle = (((hit[..., None, :2] - centres) ** 2).sum(-1) < float(markers["radius_m"]) ** 2).any(-1)
    t = np.minimum(t_sphere, t_plane)
    return np.where(np.isfinite(t), t, 0.0), on_circle & (t_plane < t_sphere)


def _scene(n_points: int):
    """Points and normals (N, 3) of the sphere, T_board_depth, meta, a depth frame (mm) and a
    GRBG frame of a grey sphere on a grey board with its four white circles in view."""
    rng = np.random.default_rng(0)
    nrm = rng.normal(size=(n_points, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = (C + R_SPHERE * nrm).astype(np.float32)
    meta = default_meta(depth_encoding="depth-mm", phases=[{"name": "albedo"}])
    T = _look_at(C + 0.6 * np.array([0.0, -np.cos(np.radians(50)), np.sin(np.radians(50))]), C)
    K_d, K_rgb = np.asarray(meta["depth"]["K"]), np.asarray(meta["rgb"]["K"])
    depth_m, _ = _ray_cast(T, K_d, (480, 640), meta["markers"])
    _, white = _ray_cast(T @ np.asarray(meta["rgb"]["T_depth_rgb"]), K_rgb, (480, 640), meta["markers"])
    depth = np.round(depth_m * 1000).astype(np.uint16)
    rgb = np.where(white, 230, 102).astype(np.uint8)    # a grey mosaic: every channel the same code
    return pts, nrm.astype(np.float32), T, meta, depth, rgb


def _runs_ms(fn, reps):
    """Wall and CPU milliseconds (two lists) of ``reps`` calls after one warm-up. CPU time
    is the process's, all threads (jax's and OpenCV's pools included): on a shared machine
    it moves less with the load than wall time does."""
    fn()
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(1e3 * (time.perf_counter() - t))
        cpu.append(1e3 * (time.process_time() - c))
    return wall, cpu


def measure_frame(n_points: int, reps: int, integrators=("fast",), budgets=(RHO_S_SAMPLES, 4096)) -> dict:
    """Wall and CPU ms of one frame's registration + calibration and histogram update (pass 1),
    and per (integrator, budget) of draw + S + sums alone ("pass2_parts", the registration
    excluded) and of a pass-2 frame as the stage pipelines it ("pass2", each of ``reps``
    runs of PASS2_RUN frames, per frame)."""
    pts, nrm, T, meta, depth, rgb = _scene(n_points)
    src = types.SimpleNamespace(meta=meta)
    geo = types.SimpleNamespace(points_board=pts, normals_board=nrm, frame_ids=np.array([0]), T_board_depth=T[None])
    ctx = types.SimpleNamespace(source=src)
    fr = _Frames(ctx, geo, 0.3)
    d_fr, c_fr = Frame(0, 0.0, "albedo", "depth", depth), Frame(1, 0.0, "albedo", "rgb", rgb)
    idx, L, eye, _ = fr.samples(d_fr, c_fr)
    hist = RhoDHistogram.empty(n_points)
    D = np.ones((n_points, 3), np.float32)
    rho_d = np.full((n_points, 3), 0.5, np.float32)
    seen = np.ones(n_points, bool)
    labels = (np.arange(n_points) % 3).astype(np.int32)
    r = {"n_points": n_points, "seen": len(idx), "reps": reps, "hist_mb": hist.nbytes / 1e6,
         "reg": _runs_ms(lambda: fr.samples(d_fr, c_fr), reps),
         "hist": _runs_ms(lambda: hist.add(idx, L / D[idx]), reps), "pass2": {}}  # each (wall, cpu)
    r["pass2_parts"] = {}
    for name in integrators:
        integ = make_integrator(name, office(128), np.float32([0.05, 0.2, 0.5]))
        sums = RhoSSums.empty(3, n_points)
        for budget in budgets:
            # the stage's rates for a pass 1 of frames like this one
            rates = even_rates(np.bincount(labels[idx], minlength=3), DRAW_FILL * budget)

            def parts():
                add_rho_s(sums, rho_s_draw(fr, integ, idx, L, eye, 1, seen, labels, D, rho_d, rates, budget),
                          labels, D, rho_d, None, 0.0)

            def frames():
                # the stage's order: register frame k, add frame k-1's sums, draw frame k
                pending = None
                for k in range(PASS2_RUN):
                    got = fr.samples(d_fr, c_fr)
                    if pending is not None:
                        add_rho_s(sums, pending, labels, D, rho_d, None, 0.0)
                    pending = rho_s_draw(fr, integ, got[0], got[1], got[2], k, seen, labels, D, rho_d, rates, budget)
                add_rho_s(sums, pending, labels, D, rho_d, None, 0.0)

            r["pass2_parts"][(name, budget)] = _runs_ms(parts, reps)
            wall, cpu = _runs_ms(frames, reps)
            r["pass2"][(name, budget)] = ([t / PASS2_RUN for t in wall], [t / PASS2_RUN for t in cpu])
    return r


def bench_frame(n_points: int, reps: int) -> None:
    r = measure_frame(n_points, reps)
    med = np.median
    t_reg, t_hist = med(r["reg"][0]), med(r["hist"][0])
    print(f"points {n_points}, seen in the frame {r['seen']} (medians, wall ms)")
    print(f"registration + calibration per frame: {t_reg:.1f} ms; histogram update: {t_hist:.1f} ms; "
          f"pass 1 frame: {t_reg + t_hist:.1f} ms; histogram memory {r['hist_mb']:.1f} MB")
    for key, (ts, cs) in r["pass2"].items():
        name, budget = key
        print(f"pass 2, {name}, {budget} S samples per frame: pass 2 frame {med(ts):.1f} ms ({med(cs):.1f} ms "
              f"CPU); alone: registration {t_reg:.1f} + draw, S and sums {med(r['pass2_parts'][key][0]):.1f} ms")


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    integrators = ("fast",) if quick else ("fast", "haar", "exact")
    r = measure_frame(100_000, 3 if quick else 7, integrators, budgets=(RHO_S_SAMPLES,))
    note = f"{r['n_points']} points, {r['seen']} seen, 640x480" + ("; quick: 3 repeats, fast only" if quick else "")
    M = lambda name, v, **kw: Metric(name, float(np.median(v)), "ms", min=min(v), max=max(v), runs=len(v),  # noqa: E731
                                     note=note, **kw)
    out = [M("appearance: RGB pass 1 registration + calibration per frame", r["reg"][0]),
           M("appearance: RGB pass 1 histogram update per frame", r["hist"][0]),
           Metric("appearance: rho_d histogram memory", r["hist_mb"], "MB", note=note)]
    for (name, budget), (ts, cs) in r["pass2"].items():
        parts = r["pass2_parts"][(name, budget)][0]
        out.append(M(f"appearance: RGB update per frame, {name} (pass 2, {budget} S samples)", ts,
                     target="<= 10" if name == "fast" else None,
                     extra={"cpu_ms": float(np.median(cs)), "draw_s_and_sums_alone_ms": float(np.median(parts)),
                            "serial_ms": float(np.median(r["reg"][0]) + np.median(parts))}))
    return out


def bench_sim(frames: int, integrators: list[str], refine: int, percentile: float, fits: list[str]) -> None:
    from appfusion.core.simulate.session import VirtualKinect
    from appfusion.core.sphere_map import equirect_to_squares

    vk = VirtualKinect("three-materials", frames=frames)
    gt = vk.groundtruth()
    obj = gt["object"]
    ids = [i for i, k, s in vk.entries if s == "depth" and vk.shots[k].phase == "albedo"]
    geo = types.SimpleNamespace(points_board=obj["vertices"].astype(np.float32),
                                normals_board=obj["normals"].astype(np.float32), frame_ids=np.array(ids),
                                T_board_depth=np.stack([vk.pose(i) for i in ids]))
    alpha = np.array([m["alpha"] for m in gt["materials"]], np.float32)
    rs_true = np.array([m["rho_s"] for m in gt["materials"]], np.float32)
    refl = types.SimpleNamespace(labels=obj["cluster"].astype(np.int32), alpha=alpha)
    # The environment in calibrated units (divided by the white marker's radiance), as the
    # lighting stage would capture it from calibrated frames.
    white = np.asarray(vk.board.white_rgb) * vk.lighting.diffuse(np.array([0.0, 0.0, 1.0]))
    env = types.SimpleNamespace(env_squares=(equirect_to_squares(vk.environment, 128) / white).astype(np.float32))
    print(f"virtual Kinect three-materials, {len(ids)} albedo frames; ground-truth geometry, labels, alpha")
    print(f"rho_d percentile {percentile}")
    print("| integrator | rho_s fit | refine | points >=5 | rho_d RMSE R | G | B | rho_s rel err per cluster (max over RGB) | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, fit, ref in itertools.product(integrators, fits, range(refine + 1)):
        opts = {"refine": ref, "percentile": percentile, "rho_s_fit": fit}
        ctx = StageContext("albedo", vk, Settings(integrator=name, options={"albedo": opts}),
                           {"geometry": geo, "reflectance": refl, "environment": env})
        t = time.perf_counter()
        g = run_albedo(ctx)
        try:
            while True:
                next(g)
        except StopIteration as e:
            res = e.value
        m = res.seen_count >= 5
        rmse = np.sqrt(((res.rho_d[m] - obj["rho_d"][m]) ** 2).mean(0))
        rel = np.abs(res.rho_s / rs_true - 1).max(1)
        print(f"| {name} | {fit} | {ref} | {m.sum()} | {rmse[0]:.4f} | {rmse[1]:.4f} | {rmse[2]:.4f} | "
              f"{', '.join(f'{x:.3f}' for x in rel)} | {time.perf_counter() - t:.0f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--sim", action="store_true")
    ap.add_argument("--sim-frames", type=int, default=120)
    ap.add_argument("--integrators", default="fast,haar,exact")
    ap.add_argument("--refine", type=int, default=1)
    ap.add_argument("--percentile", type=float, default=0.1)
    ap.add_argument("--rho-s-fit", default="within,pooled", help="the albedo stage's rho_s_fit options to compare")
    args = ap.parse_args()
    bench_frame(args.points, args.reps)
    if args.sim:
        bench_sim(args.sim_frames, args.integrators.split(","), args.refine, args.percentile, args.rho_s_fit.split(","))


if __name__ == "__main__":
    main()
