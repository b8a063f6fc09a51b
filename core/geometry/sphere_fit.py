"""Least-squares sphere fit (§4.3) for the mirror ball, in jax.

The ball's fused geometry is noisy (a mirror returns little IR where it does not reflect
the emitter straight back), so the paper replaces it with the best-fitting sphere. The
algebraic fit (linear in centre and c = r^2 - |centre|^2) starts a few Gauss-Newton
steps on the geometric distances; points beyond three RMS are dropped once and the fit
repeated. The RMS residual decides whether the capture is a ball at all.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SphereFit:
    center: np.ndarray     # (3,)
    radius_m: float
    rms_m: float           # RMS of |p - centre| - r over the inliers
    n_inliers: int


class SphereFitError(ValueError):
    """The points are not a sphere (or too few)."""


def _gn_sphere(P, c0, r0, n_iter: int = 10):
    import jax
    import jax.numpy as jnp

    @jax.jit
    def run(P, x0):
        def step(_, x):
            d = P - x[:3]
            dist = jnp.sqrt((d * d).sum(1))
            res = dist - x[3]
            J = jnp.concatenate([-d / dist[:, None], -jnp.ones((len(P), 1), P.dtype)], 1)
            return x - jnp.linalg.solve(J.T @ J + 1e-12 * jnp.eye(4, dtype=P.dtype), J.T @ res)

        return jax.lax.fori_loop(0, n_iter, step, x0)

    x = run(jnp.asarray(P, jnp.float32), jnp.asarray(np.r_[c0, r0], jnp.float32))
    return np.asarray(x, np.float64)


def fit_sphere(points: np.ndarray, max_rms_m: float | None = None) -> SphereFit:
    """Fit a sphere to points (N >= 10, 3). Raises SphereFitError when the RMS residual
    exceeds ``max_rms_m`` (the capture is rejected) or there are too few points."""
    P = np.asarray(points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 10:
        raise SphereFitError(f"sphere fit needs at least 10 points (N, 3), got shape {P.shape}")
    keep = np.ones(len(P), bool)
    for _ in range(2):
        Q = P[keep]
        m = Q.mean(0)   # centring keeps the linear system well conditioned in float
        A = np.concatenate([2 * (Q - m), np.ones((len(Q), 1))], 1)
        sol = np.linalg.lstsq(A, ((Q - m) ** 2).sum(1), rcond=None)[0]
        c0 = sol[:3] + m
        r0 = np.sqrt(max(sol[3] + (sol[:3] ** 2).sum(), 1e-12))
        x = _gn_sphere(Q - m, c0 - m, r0)
        c, r = x[:3] + m, abs(x[3])
        res = np.linalg.norm(P - c, axis=1) - r
        rms = float(np.sqrt((res[keep] ** 2).mean()))
        keep = np.abs(res) <= max(3 * rms, 1e-6)
    res = np.linalg.norm(P[keep] - c, axis=1) - r
    fit = SphereFit(c, float(r), float(np.sqrt((res ** 2).mean())), int(keep.sum()))
    if max_rms_m is not None and fit.rms_m > max_rms_m:
        raise SphereFitError(f"the ball is not spherical enough: fit residual {fit.rms_m * 1000:.2f} mm RMS "
                             f"(radius {fit.radius_m * 1000:.1f} mm) exceeds {max_rms_m * 1000:.2f} mm")
    return fit
