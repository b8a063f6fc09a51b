"""IR reflectometry benchmarks: the paper's §5.1 table, per-frame fusion, cluster refresh,
buffer memory (100k points, 640x488 IR frames).

    .venv/bin/python benchmarks/bench_brdf.py            # everything
    .venv/bin/python benchmarks/bench_brdf.py --quick    # smaller §5.1 run

Prints medians; never asserts on time.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def table51(quick: bool) -> None:
    from appfusion.core.brdf import sim51

    cfg = sim51.Sim51Config(n_samples=400_000 if quick else 2_000_000)
    t = time.perf_counter()
    rows = sim51.run(cfg=cfg)
    print(f"\n§5.1 simulation: {cfg.n_samples} random bistatic pairs per alpha, {cfg.distance_m * 100:.0f} cm, "
          f"baseline {cfg.baseline_m * 100:.1f} cm, HBSAB {cfg.res}^2 ({time.perf_counter() - t:.0f} s)")
    print(" alpha | paper (wi = wo)      | bistatic")
    for r in rows:
        print(f" {r['alpha']:.2f}  | {r['alpha_paper']:.5f} {100 * r['err_paper']:6.3f}% | "
              f"{r['alpha_bistatic']:.5f} {100 * r['err_bistatic']:6.3f}%")
    print(f" max relative error: paper {100 * max(r['err_paper'] for r in rows):.3f}% (paper reports 0.26%), "
          f"bistatic {100 * max(r['err_bistatic'] for r in rows):.3f}%")


REFRESH_EVERY = 4   # frames fused between two timed refreshes


def measure_live(n_points: int = 100_000, n_frames: int = 40, res: int = 32, n_refresh: int = 6,
                 n_fit: int = 5) -> dict:
    """Milliseconds per frame of fusion (frames 4..) and host work, per warm refresh (3..),
    per Ward fit of one buffer and of 256 batched, and the buffers' memory in MB.

    The refreshes come every REFRESH_EVERY frames over the last frames, as the stage's do
    while it fuses, so each sees buffers (and a cut) that have changed since the last one;
    n_frames must leave room for them."""
    import jax.numpy as jnp

    from appfusion.core.brdf import brdf_cut, hbsab, synth
    from appfusion.core.brdf.fit import FitConfig, fit, fit_batch
    from appfusion.core.brdf.fusion import fuse_frame, padded_length
    from appfusion.core.calib.emitter_gain import EmitterGain, EmitterGrid, ray_depths
    from appfusion.core.geometry.registration import project_visible

    P, N = synth.sphere_cap(n_points)
    alpha = np.where(P[:, 0] > 0, 0.3, 0.1).astype(np.float32)
    cfg = brdf_cut.CutConfig()
    t = time.perf_counter()
    tree = brdf_cut.build_tree(P, N, cfg)
    t_tree = time.perf_counter() - t
    F = hbsab.local_frames(N)
    sums = jnp.asarray(hbsab.empty(tree.n_leaves, res))
    Pj, Fj, Lj = jnp.asarray(P), jnp.asarray(F), jnp.asarray(tree.leaf_of_point)
    idx_p = np.zeros(n_points, np.int32)
    cnt_p = np.zeros(n_points, np.float32)
    fuse_ms, host_ms, seen_n = [], [], []
    ir = np.random.default_rng(0).integers(0, 1024, (488, 640)).astype(np.uint16)
    # a calibrated Kinect: the emitter's gain map is looked up per sample
    K = np.array([[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]])
    K_d = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])
    grid = EmitterGrid.for_camera(K, (488, 640), 0.075)
    gain_map = EmitterGain(np.random.default_rng(1).uniform(0.5, 1.5, (grid.height, grid.width)).astype(np.float32),
                           np.full((grid.height, grid.width), 60, np.int32), grid.f_px)
    depth_m = np.full((480, 640), 0.5, np.float32)
    e_depth = np.array([0.075, 0.0, 0.0])
    gain_p = np.ones(n_points, np.float32)
    refresh_at = {n_frames - REFRESH_EVERY * j for j in range(n_refresh)}
    if min(refresh_at) < 1:
        raise ValueError(f"measure_live: {n_frames} frames leave no room for {n_refresh} refreshes "
                         f"{REFRESH_EVERY} frames apart")
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    prev = None
    ref, ref_cpu = [], []
    for i, (seen, counts, cam, em) in enumerate(synth.ir_frames(P, N, F, alpha, n_frames, seed=1), 1):
        t0 = time.perf_counter()
        # what the stage does on the host per frame: gather counts at pixels, look the
        # emitter's gain up, pad
        pix = np.stack([seen % 640, seen % 488], 1)
        _ = ir[pix[:, 1], pix[:, 0]]
        m = len(seen)
        z = ray_depths(depth_m, pix, K, K_d, P[seen, 2])
        gain_p[:m] = gain_map.at(grid.cells_of_pixels(pix, z, K, e_depth))
        n_pad = padded_length(m, n_points)
        idx_p[:m], cnt_p[:m] = seen, counts
        valid = np.arange(n_pad) < m
        a = (jnp.asarray(idx_p[:n_pad]), jnp.asarray(cnt_p[:n_pad]), jnp.asarray(valid))
        gain = jnp.asarray(gain_p[:n_pad])
        t1 = time.perf_counter()
        sums = fuse_frame(sums, Pj, Fj, Lj, *a, jnp.asarray(cam), jnp.asarray(em), jnp.float32(8.0),
                          jnp.float32(0.9), res=res, min_cos=0.15, bistatic=True, gain=gain)
        sums.block_until_ready()
        t2 = time.perf_counter()
        host_ms.append((t1 - t0) * 1e3)
        fuse_ms.append((t2 - t1) * 1e3)
        seen_n.append(m)
        if i in refresh_at:
            t0, c0 = time.perf_counter(), time.process_time()
            prev = brdf_cut.refresh(tree, np.asarray(sums), 4, cfg, fc, prev=prev, restart=prev is None)
            ref.append((time.perf_counter() - t0) * 1e3)
            # the process's CPU time, all threads: it moves less with a shared machine's load
            ref_cpu.append((time.process_time() - c0) * 1e3)
    # registration of one frame (geometry.registration, another package) for scale
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0, 0, 0.5]
    reg = []
    for _ in range(5):
        t0 = time.perf_counter()
        project_visible(P, N, T, K, (488, 640))
        reg.append((time.perf_counter() - t0) * 1e3)

    leaf_sums = np.asarray(sums)
    t0 = time.perf_counter()
    brdf_cut.refresh(tree, leaf_sums, 4, cfg, fc, restart=True)
    fresh = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    brdf_cut.refresh(tree, leaf_sums, 4, cfg, fc, restart=True, last=True)   # the stage's last, with smoothing
    last = (time.perf_counter() - t0) * 1e3
    one = jnp.asarray(leaf_sums[int(np.argmax(leaf_sums[..., 0].sum(1)))])
    fit_one, fit_leaves = [], []
    for i in range(n_fit + 1):   # the first call compiles
        t0 = time.perf_counter()
        fit(one, fc)["alpha"].block_until_ready()
        t1 = time.perf_counter()
        fit_batch(leaf_sums[:256], fc)   # as many buffers as a typical cut
        t2 = time.perf_counter()
        if i:
            fit_one.append((t1 - t0) * 1e3)
            fit_leaves.append((t2 - t1) * 1e3)

    E, C = res * res, hbsab.NCH
    per_point = P.nbytes + N.nbytes + F.nbytes + 2 * tree.leaf_of_point.nbytes + idx_p.nbytes + cnt_p.nbytes
    mem = {"leaf buffers": leaf_sums.nbytes / 2**20, "node weights": tree.n_nodes * E * 4 / 2**20,
           "cut buffers": len(prev.cut) * E * C * 4 / 2**20, "cluster buffers": prev.k * E * C * 4 / 2**20,
           "per-point arrays": per_point / 2**20}
    return {"n_points": n_points, "n_frames": n_frames, "res": res, "channels": C, "n_leaves": tree.n_leaves,
            "n_nodes": tree.n_nodes, "min_leaf": cfg.min_leaf, "restarts": cfg.restarts, "tree_s": t_tree,
            "seen": seen_n, "fuse_ms": fuse_ms[3:], "host_ms": host_ms[3:], "reg_ms": reg, "refresh_ms": ref[2:], "refresh_cpu_ms": ref_cpu[2:],
            "fresh_ms": fresh, "last_ms": last, "cut": len(prev.cut), "reliable": int(prev.cut_reliable.sum()),
            "fit_one_ms": fit_one, "fit_leaves_ms": fit_leaves, "mem_mb": mem}


def live(n_points: int = 100_000, n_frames: int = 40, res: int = 32) -> None:
    r = measure_live(n_points, n_frames, res)
    med = np.median
    mem = r["mem_mb"]
    print(f"\nlive: {n_points} points, {r['n_leaves']} leaves / {r['n_nodes']} nodes (min leaf {r['min_leaf']}, "
          f"tree built in {r['tree_s']:.2f} s), HBSAB {res}^2 x {r['channels']} channels, {n_frames} frames, median "
          f"{int(med(r['seen']))} points seen per frame")
    print(" per-frame fusion (jitted scatter-add, padded as the stage pads, after compile): "
          f"median {med(r['fuse_ms']):.2f} ms "
          f"(host gather, gain lookup + padding {med(r['host_ms']):.2f} ms) [target <= 10 ms]")
    print(f" registration project_visible (geometry package): median {med(r['reg_ms']):.1f} ms")
    print(f" cluster refresh, warm-started, every {REFRESH_EVERY} frames while fusing (after compile): "
          f"median {med(r['refresh_ms']):.1f} ms "
          f"({med(r['refresh_cpu_ms']):.1f} ms CPU); "
          f"fresh k-means++ with {r['restarts']} restarts {r['fresh_ms']:.1f} ms, the stage's last (label "
          f"smoothing) {r['last_ms']:.0f} ms; cut {r['cut']} nodes, "
          f"{r['reliable']} reliable [target <= 100 ms]")
    print(f" Ward fit: one buffer {med(r['fit_one_ms']):.2f} ms, 256 buffers batched "
          f"{med(r['fit_leaves_ms']):.1f} ms")
    print(" memory: " + ", ".join(f"{k} {v:.1f} MB" for k, v in mem.items())
          + f"; total {sum(mem.values()):.1f} MB [target <= 256 MB]")


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    r = measure_live(n_frames=24 if quick else 40, n_refresh=5 if quick else 6, n_fit=2 if quick else 5)
    note = (f"quick: {len(r['fuse_ms'])} frames, {len(r['refresh_ms'])} refreshes" if quick else "") \
        + f"; {r['n_points']} points, {r['n_leaves']} leaves, HBSAB {r['res']}^2"
    M = lambda name, v, **kw: Metric(name, float(np.median(v)), "ms", min=min(v), max=max(v), runs=len(v),  # noqa: E731
                                     note=note.lstrip("; "), **kw)
    mem = r["mem_mb"]
    return [M("brdf: IR fusion per frame", r["fuse_ms"], target="<= 10", extra={"host_ms": float(np.median(r["host_ms"]))}),
            M("brdf: IR host gather, gain lookup + padding per frame", r["host_ms"]),
            M("brdf: cluster refresh (warm-started)", r["refresh_ms"], target="<= 100",
              extra={"fresh_ms": r["fresh_ms"], "last_ms": r["last_ms"], "cut_nodes": r["cut"],
                     "cpu_ms": float(np.median(r["refresh_cpu_ms"]))}),
            M("brdf: Ward fit, one buffer", r["fit_one_ms"]),
            M("brdf: Ward fit, 256 buffers batched", r["fit_leaves_ms"]),
            Metric("brdf: memory of all IR buffers", sum(mem.values()), "MB", target="<= 256",
                   note=note.lstrip("; "), extra={k: round(v, 2) for k, v in mem.items()})]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smaller §5.1 simulation")
    ap.add_argument("--skip-51", action="store_true", help="only the live figures")
    args = ap.parse_args()
    import os

    print(f"cores visible: {os.cpu_count()}")
    live()
    if not args.skip_51:
        table51(args.quick)


if __name__ == "__main__":
    main()
