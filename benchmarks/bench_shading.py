"""Integrators of eq. 4 against the exact sum: accuracy, memory and time.

For each environment and Ward alpha in {0.05, 0.1, 0.2, 0.5}: normals uniform over the
sphere, views uniform over each normal's hemisphere with n.wo >= --min-cos (the albedo
stage's grazing cut-off). Relative error per query = sum_c |X_c - exact_c| / sum_c exact_c.
Prints mean and p99 of D and S errors, precomputed memory, build time and the median
time per 100,000 evaluations (padded to one static shape).

    .venv/bin/python benchmarks/bench_shading.py [--queries 1500] [--envs office,sim-office]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from appfusion.core.shading.integrator import make_integrator
from appfusion.core.shading.procedural_env import office, sky

ALPHAS = np.array([0.05, 0.1, 0.2, 0.5], np.float32)


def _env(name: str) -> np.ndarray:
    if name == "office":
        return office(128)
    if name == "sky":
        return sky(128)
    from appfusion.core.simulate import environment as simenv
    from appfusion.core.sphere_map import equirect_to_squares

    return equirect_to_squares(simenv.make(name.removeprefix("sim-")), 128)


def _queries(m: int, min_cos: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    out_n, out_v = [], []
    while sum(len(x) for x in out_n) < m:
        n = rng.normal(size=(4 * m, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        v = rng.normal(size=(4 * m, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v = np.where((v * n).sum(1, keepdims=True) < 0, -v, v)
        k = (v * n).sum(1) >= min_cos
        out_n.append(n[k])
        out_v.append(v[k])
    return (np.concatenate(out_n)[:m].astype(np.float32), np.concatenate(out_v)[:m].astype(np.float32))


def _rel(x, ref):
    return np.abs(x - ref).sum(1) / np.maximum(ref.sum(1), 1e-12)


def _time(fn, reps=3):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        np.asarray(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def measure(envs=("office", "sim-office"), integrators=("fast", "haar"), queries: int = 1500,
            min_cos: float = 0.3, timing_points: int = 100_000, reps: int = 3) -> list[dict]:
    """One row per (env, integrator, alpha): D/S relative errors against ``exact``, memory,
    build seconds and the median ms per 100k evaluations of D and S (haar: one timed run)."""
    n, v = _queries(queries, min_cos)
    big_n, big_v = _queries(timing_points, min_cos, seed=1)
    rows = []
    for env_name in envs:
        env = _env(env_name)
        ex = make_integrator("exact", env, ALPHAS)
        De = np.asarray(ex.diffuse(n))
        Se = [np.asarray(ex.specular(n, v, np.full(len(n), k))) for k in range(len(ALPHAS))]
        for name in integrators:
            t = time.perf_counter()
            it = make_integrator(name, env, ALPHAS)
            build = time.perf_counter() - t
            d = _rel(np.asarray(it.diffuse(n)), De)
            scale = 1e5 / timing_points * 1e3
            td = _time(lambda: it.diffuse(big_n), reps) * scale
            cl = np.arange(len(big_n)) % len(ALPHAS)
            ts = _time(lambda: it.specular(big_n, big_v, cl), reps=1 if name == "haar" else reps) * scale
            for k, a in enumerate(ALPHAS):
                s = _rel(np.asarray(it.specular(n, v, np.full(len(n), k))), Se[k])
                rows.append({"env": env_name, "integrator": name, "alpha": float(a), "d_mean": float(d.mean()),
                             "d_p99": float(np.percentile(d, 99)), "s_mean": float(s.mean()),
                             "s_p99": float(np.percentile(s, 99)), "memory_mb": it.nbytes / 1e6, "build_s": build,
                             "d_ms_100k": td, "s_ms_100k": ts, "queries": len(n), "timing_points": timing_points})
    return rows


def collect(quick: bool) -> list:
    from appfusion.benchmarks.common import Metric

    rows = measure(envs=("office",) if quick else ("office", "sim-office"),
                   integrators=("fast",) if quick else ("fast", "haar"), queries=500 if quick else 1500, timing_points=20_000 if quick else 100_000, reps=1 if quick else 3)
    note = "quick: fast only, office only, 20k evaluations timed once" if quick else "office + sim-office"
    out = []
    for name in dict.fromkeys(r["integrator"] for r in rows):
        rs = [r for r in rows if r["integrator"] == name and r["alpha"] == ALPHAS[0]]  # one row per env
        for key, label, unit, kw in (
                ("d_ms_100k", "D per 100k evaluations", "ms", {}),
                ("s_ms_100k", "S per 100k evaluations", "ms", {}),
                ("memory_mb", "lighting precompute memory", "MB", {"paper": "9.1 GB + 145 MB (500 alphas)"}),
                ("build_s", "precompute build", "s", {})):
            v = [r[key] for r in rs]
            out.append(Metric(f"shading: {name} {label}", float(np.median(v)), unit, min=min(v), max=max(v),
                              runs=len(v), note=note, **kw))
        err = [r for r in rows if r["integrator"] == name]
        out.append(Metric(f"shading: {name} S mean relative error (worst alpha, env)", max(r["s_mean"] for r in err),
                          "", target="<= 0.02" if name == "fast" else None, note=note,
                          extra={"s_p99_worst": max(r["s_p99"] for r in err), "d_mean_worst": max(r["d_mean"] for r in err)}))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=1500)
    ap.add_argument("--envs", default="office,sim-office")
    ap.add_argument("--min-cos", type=float, default=0.3)
    ap.add_argument("--integrators", default="fast,haar")
    ap.add_argument("--timing-points", type=int, default=100_000)
    args = ap.parse_args()
    rows = measure(args.envs.split(","), args.integrators.split(","), args.queries, args.min_cos, args.timing_points)
    print(f"queries per alpha: {rows[0]['queries']}, n.wo >= {args.min_cos}; timing at {args.timing_points} evaluations")
    print("| env | integrator | alpha | D mean | D p99 | S mean | S p99 | memory MB | build s | D ms/100k | S ms/100k |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['integrator']} | {r['alpha']:g} | {r['d_mean']:.4f} | {r['d_p99']:.4f} | "
              f"{r['s_mean']:.4f} | {r['s_p99']:.4f} | {r['memory_mb']:.1f} | {r['build_s']:.1f} | "
              f"{r['d_ms_100k']:.0f} | {r['s_ms_100k']:.0f} |")
    print("paper (500 alphas): 9.1 GB wavelet BRDF slices + 145 MB pre-rotated environment")


if __name__ == "__main__":
    main()
