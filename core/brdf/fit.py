"""Ward roughness from an HBSAB (paper §5.1): samples, diffuse level, non-linear fit.

Entries whose weight exceeds ``w_min`` become BRDF samples with wi = wo = h (h = the
entry's sample centroid, or its centre) and value v. The diffuse level is the minimum
over the samples (the paper), a low percentile, or a free parameter of the fit (options
that noise biases less: a minimum over noisy entries sits below the truth). What is left
is fitted with ``rho_s * f_ward(alpha; h, h)`` by Levenberg-Marquardt, weighted by
the entries' weights (an entry's weight is proportional to its inverse variance).

The bistatic option multiplies the model by each entry's mean q (see :mod:`.hbsab`),
which turns the paper's lobe into the true lobe of the samples' own wi and wo.

Everything is jitted with static shapes; :func:`fit_many` is the same fit vmapped over
buffers (clusters).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import hbsab
from .ward import ward_lobe_h, ward_specular_and_jacobian

ALPHA_MIN, ALPHA_MAX = 0.005, 2.0
_ALPHA_GRID = np.geomspace(0.01, 1.5, 64).astype(np.float32)


@dataclass(frozen=True)
class FitConfig:
    """w_min: entry weight threshold; diffuse: "min" (paper), "percentile" (at ``percentile`` %)
    or "fit" (a third least-squares parameter, started at the percentile);
    bistatic: use the entries' mean q; centroid: place samples at their centroid; subsamples:
    the model of an entry is the lobe averaged over a subsamples^2 grid spanning one entry
    (around the centroid), since its samples spread over the entry (1 = a point model); min_entries:
    fewer samples than this and the fit is not run; iters: LM iterations."""

    w_min: float = 1.0
    diffuse: str = "min"
    percentile: float = 5.0
    bistatic: bool = False
    centroid: bool = True
    subsamples: int = 4
    min_entries: int = 12
    iters: int = 40

    def __post_init__(self):
        if self.diffuse not in ("min", "percentile", "fit"):
            raise ValueError(f"FitConfig.diffuse={self.diffuse!r}: must be 'min', 'percentile' or 'fit'")
        if not 0.0 <= float(self.percentile) <= 50.0:
            raise ValueError(f"FitConfig.percentile={self.percentile}: must be in [0, 50]")
        if not 1 <= int(self.subsamples) <= 16:
            raise ValueError(f"FitConfig.subsamples={self.subsamples}: must be between 1 and 16")
        if float(self.w_min) < 0:
            raise ValueError(f"FitConfig.w_min={self.w_min}: must be >= 0")


def samples(sums: jnp.ndarray, cfg: FitConfig) -> dict[str, jnp.ndarray]:
    """BRDF samples of one buffer (E, NCH): mask, weight, value, q, each (E,), and cos_h (E, s^2)
    of the entry's subsample grid."""
    a = hbsab.averages(sums)
    mask = a["w"] > cfg.w_min
    res = int(round(sums.shape[-2] ** 0.5))
    uv = a["uv"] if cfg.centroid else jnp.asarray(hbsab.entry_centres(res))
    n = int(cfg.subsamples)
    off = ((np.arange(n) + 0.5) / n - 0.5) / res
    grid = np.stack(np.meshgrid(off, off), -1).reshape(-1, 2).astype(np.float32)
    sub = jnp.clip(uv[:, None, :] + jnp.asarray(grid), 0.0, 1.0)
    cos_h = hbsab.square_to_hemi(sub)[..., 2]
    return {"mask": mask, "w": jnp.where(mask, a["w"], 0.0), "v": a["v"], "q": a["q"], "cos_h": cos_h}


def diffuse_level(v: jnp.ndarray, mask: jnp.ndarray, cfg: FitConfig) -> jnp.ndarray:
    """Minimum (or low percentile) of the masked values v (E,); 0 when nothing is masked."""
    n = jnp.sum(mask)
    s = jnp.sort(jnp.where(mask, v, jnp.inf))
    if cfg.diffuse == "min":
        k = jnp.zeros((), jnp.int32)
    else:
        k = jnp.floor(cfg.percentile / 100.0 * jnp.maximum(n - 1, 0)).astype(jnp.int32)
    return jnp.where(n > 0, s[k], 0.0)


def _fit_one(sums: jnp.ndarray, cfg: FitConfig) -> dict[str, jnp.ndarray]:
    s = samples(sums, cfg)
    mask, w, v, cos_h = s["mask"], s["w"], s["v"], s["cos_h"]
    free = cfg.diffuse == "fit"
    start = FitConfig(**{**cfg.__dict__, "diffuse": "percentile"}) if free else cfg
    d0 = diffuse_level(v, mask, start)
    q = s["q"] if cfg.bistatic else jnp.ones_like(v)
    cos_io = cos_h * cos_h

    def model(p):
        m, J = ward_specular_and_jacobian(p[0], p[1], cos_h, cos_io)
        # Parameters (alpha, rho_s, diffuse); the diffuse column is zero unless it is fitted.
        J = jnp.concatenate([J.mean(-2) * q[:, None], jnp.full((v.shape[0], 1), float(free))], -1)
        return p[2] + m.mean(-1) * q, J

    def cost(p):
        return jnp.sum(w * jnp.where(mask, v - model(p)[0], 0.0) ** 2)

    # Start from the best of a grid in alpha, rho_s in closed form (it enters linearly).
    y0 = jnp.where(mask, v - d0, 0.0)
    f_grid = ward_lobe_h(jnp.asarray(_ALPHA_GRID)[:, None, None], cos_h, cos_io).mean(-1) * q
    rho_grid = jnp.sum(w * y0 * f_grid, -1) / jnp.maximum(jnp.sum(w * f_grid * f_grid, -1), 1e-30)
    c_grid = jnp.sum(w * (y0 - rho_grid[:, None] * f_grid) ** 2, -1)
    k0 = jnp.argmin(c_grid)
    p0 = jnp.stack([jnp.asarray(_ALPHA_GRID)[k0], rho_grid[k0], d0])
    fixed = jnp.diag(jnp.array([0.0, 0.0, 0.0 if free else 1.0]))

    def normal_eq(p):
        m, J = model(p)
        Jw = J * w[:, None]
        return Jw.T @ J + fixed, Jw.T @ jnp.where(mask, v - m, 0.0)

    def lm_step(_, state):
        p, lam, c = state
        A, g = normal_eq(p)
        dp = jnp.linalg.solve(A + lam * jnp.diag(jnp.diag(A) + 1e-30), g)
        pn = (p + dp).at[0].set(jnp.clip(p[0] + dp[0], ALPHA_MIN, ALPHA_MAX))
        cn = cost(pn)
        better = jnp.isfinite(cn) & (cn < c)
        return (jnp.where(better, pn, p), jnp.where(better, lam * 0.3, lam * 4.0), jnp.where(better, cn, c))

    p, _, c = jax.lax.fori_loop(0, cfg.iters, lm_step, (p0, jnp.float32(1e-3), cost(p0)))
    n = jnp.sum(mask)
    A, _ = normal_eq(p)
    n_par = 3 if free else 2
    cov = jnp.linalg.inv(A) * (c / jnp.maximum(n - n_par, 1))
    wsum = jnp.maximum(jnp.sum(w), 1e-30)
    ok = (n >= cfg.min_entries) & (p[1] > 0) & jnp.isfinite(p[0])
    return {"alpha": p[0], "rho_s": p[1], "diffuse": p[2], "alpha_sigma": jnp.sqrt(jnp.maximum(cov[0, 0], 0.0)),
            "rms": jnp.sqrt(c / wsum), "n_samples": n, "ok": ok}


@partial(jax.jit, static_argnames=("cfg",))
def fit(sums: jnp.ndarray, cfg: FitConfig = FitConfig()) -> dict[str, jnp.ndarray]:
    """Fit one buffer (E, NCH). Returns scalars: alpha, rho_s (in the buffer's value units),
    diffuse (the subtracted level), alpha_sigma (1-sigma from the Gauss-Newton covariance
    scaled by the residual), rms (weighted residual), n_samples, ok (enough samples and a
    positive specular)."""
    return _fit_one(sums, cfg)


@partial(jax.jit, static_argnames=("cfg",))
def fit_many(sums: jnp.ndarray, cfg: FitConfig = FitConfig()) -> dict[str, jnp.ndarray]:
    """:func:`fit` vmapped over buffers (K, E, NCH); every output is (K,)."""
    return jax.vmap(lambda s: _fit_one(s, cfg))(sums)
