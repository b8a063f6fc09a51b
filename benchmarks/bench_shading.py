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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=1500)
    ap.add_argument("--envs", default="office,sim-office")
    ap.add_argument("--min-cos", type=float, default=0.3)
    ap.add_argument("--integrators", default="fast,haar")
    ap.add_argument("--timing-points", type=int, default=100_000)
    args = ap.parse_args()
    n, v = _queries(args.queries, args.min_cos)
    big_n, big_v = _queries(args.timing_points, args.min_cos, seed=1)
    print(f"queries per alpha: {len(n)}, n.wo >= {args.min_cos}; timing at {args.timing_points} evaluations")
    print("| env | integrator | alpha | D mean | D p99 | S mean | S p99 | memory MB | build s | D ms/100k | S ms/100k |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for env_name in args.envs.split(","):
        env = _env(env_name)
        ex = make_integrator("exact", env, ALPHAS)
        De = np.asarray(ex.diffuse(n))
        Se = [np.asarray(ex.specular(n, v, np.full(len(n), k))) for k in range(len(ALPHAS))]
        for name in args.integrators.split(","):
            t = time.perf_counter()
            it = make_integrator(name, env, ALPHAS)
            build = time.perf_counter() - t
            d = _rel(np.asarray(it.diffuse(n)), De)
            scale = 1e5 / args.timing_points * 1e3
            td = _time(lambda: it.diffuse(big_n)) * scale
            cl = np.arange(len(big_n)) % len(ALPHAS)
            ts = _time(lambda: it.specular(big_n, big_v, cl), reps=1 if name == "haar" else 3) * scale
            for k, a in enumerate(ALPHAS):
                s = _rel(np.asarray(it.specular(n, v, np.full(len(n), k))), Se[k])
                print(f"| {env_name} | {name} | {a:g} | {d.mean():.4f} | {np.percentile(d, 99):.4f} | "
                      f"{s.mean():.4f} | {np.percentile(s, 99):.4f} | {it.nbytes / 1e6:.1f} | {build:.1f} | "
                      f"{td:.0f} | {ts:.0f} |", flush=True)
    print("paper (500 alphas): 9.1 GB wavelet BRDF slices + 145 MB pre-rotated environment")


if __name__ == "__main__":
    main()
