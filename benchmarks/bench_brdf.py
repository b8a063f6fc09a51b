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


def live(n_points: int = 100_000, n_frames: int = 40, res: int = 32) -> None:
    import jax.numpy as jnp

    from appfusion.core.brdf import brdf_cut, hbsab, synth
    from appfusion.core.brdf.fit import FitConfig
    from appfusion.core.brdf.fusion import fuse_frame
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
    for seen, counts, cam, em in synth.ir_frames(P, N, F, alpha, n_frames, seed=1):
        t0 = time.perf_counter()
        # what the stage does on the host per frame: gather counts at pixels, pad
        pix = np.stack([seen % 640, seen % 488], 1)
        _ = ir[pix[:, 1], pix[:, 0]]
        m = len(seen)
        idx_p[:m], cnt_p[:m] = seen, counts
        valid = np.arange(n_points) < m
        a = (jnp.asarray(idx_p), jnp.asarray(cnt_p), jnp.asarray(valid))
        t1 = time.perf_counter()
        sums = fuse_frame(sums, Pj, Fj, Lj, *a, jnp.asarray(cam), jnp.asarray(em), jnp.float32(8.0),
                          jnp.float32(0.9), res=res, min_cos=0.15, bistatic=True)
        sums.block_until_ready()
        t2 = time.perf_counter()
        host_ms.append((t1 - t0) * 1e3)
        fuse_ms.append((t2 - t1) * 1e3)
        seen_n.append(m)
    # registration of one frame (geometry.registration, another package) for scale
    K = np.array([[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0, 0, 0.5]
    reg = []
    for _ in range(5):
        t0 = time.perf_counter()
        project_visible(P, N, T, K, (488, 640))
        reg.append((time.perf_counter() - t0) * 1e3)

    leaf_sums = np.asarray(sums)
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    prev = None
    ref = []
    for i in range(6):
        t0 = time.perf_counter()
        prev = brdf_cut.refresh(tree, leaf_sums, 4, cfg, fc, prev=prev, restart=(i == 0))
        ref.append((time.perf_counter() - t0) * 1e3)
    t0 = time.perf_counter()
    brdf_cut.refresh(tree, leaf_sums, 4, cfg, fc, restart=True)
    fresh = (time.perf_counter() - t0) * 1e3

    E, C = res * res, hbsab.NCH
    leaf_mb = leaf_sums.nbytes / 2**20
    node_w_mb = tree.n_nodes * E * 4 / 2**20
    cut = len(prev.cut)
    cut_mb = cut * E * C * 4 / 2**20
    cluster_mb = prev.k * E * C * 4 / 2**20
    per_point_mb = (P.nbytes + N.nbytes + F.nbytes + 2 * tree.leaf_of_point.nbytes + idx_p.nbytes + cnt_p.nbytes) / 2**20
    print(f"\nlive: {n_points} points, {tree.n_leaves} leaves / {tree.n_nodes} nodes (min leaf {cfg.min_leaf}, "
          f"tree built in {t_tree:.2f} s), HBSAB {res}^2 x {C} channels, {n_frames} frames, median "
          f"{int(np.median(seen_n))} points seen per frame")
    print(f" per-frame fusion (jitted scatter-add, after compile): median {np.median(fuse_ms[3:]):.2f} ms "
          f"(host gather + padding {np.median(host_ms[3:]):.2f} ms) [target <= 10 ms]")
    print(f" registration project_visible (geometry package): median {np.median(reg):.1f} ms")
    print(f" cluster refresh, warm-started (after compile): median {np.median(ref[2:]):.1f} ms; "
          f"fresh k-means++ with {cfg.restarts} restarts {fresh:.1f} ms; cut {cut} nodes, "
          f"{int(prev.cut_reliable.sum())} reliable [target <= 100 ms]")
    print(f" memory: leaf buffers {leaf_mb:.1f} MB (persistent), node weights {node_w_mb:.1f} MB + cut buffers "
          f"{cut_mb:.1f} MB + cluster buffers {cluster_mb:.2f} MB (during a refresh), per-point arrays "
          f"{per_point_mb:.1f} MB; total {leaf_mb + node_w_mb + cut_mb + cluster_mb + per_point_mb:.1f} MB "
          f"[target <= 256 MB]")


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
