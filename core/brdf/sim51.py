"""The paper's §5.1 simulation: how much does assuming wi = wo cost in fitted alpha?

Synthetic Ward BRDFs (alpha 0.05 .. 0.75) are sampled at random bistatic direction
pairs of a Kinect-like sensor 40 cm away: the receiver looks from a random direction
wo of the hemisphere, the emitter sits 7.5 cm beside it in a random direction across
the line of sight. The exact BRDF values go through an HBSAB and are fitted, once with
the paper's assumption (wi = wo = h) and once with the bistatic option; the fitted alpha
is compared with the truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from . import hbsab
from .fit import FitConfig, fit
from .ward import ward_brdf


@dataclass(frozen=True)
class Sim51Config:
    distance_m: float = 0.40
    baseline_m: float = 0.075
    n_samples: int = 2_000_000
    res: int = 64
    min_cos: float = 0.15
    rho_d: float = 0.3
    rho_s: float = 0.2
    batch: int = 500_000


def random_pairs(rng: np.random.Generator, n: int, distance_m: float, baseline_m: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """n random (wi, wo) pairs (n, 3) each, local frame, wo uniform over the hemisphere."""
    z = rng.uniform(0.0, 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    r = np.sqrt(1.0 - z * z)
    wo = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    # A random unit vector across the line of sight: the sensor's roll is arbitrary.
    a = rng.normal(size=(n, 3))
    a -= (a * wo).sum(-1, keepdims=True) * wo
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    e = distance_m * wo + baseline_m * a
    wi = e / np.linalg.norm(e, axis=-1, keepdims=True)
    return wi.astype(np.float32), wo.astype(np.float32)


def fill_buffer(alpha: float, cfg: Sim51Config, seed: int = 0) -> np.ndarray:
    """One HBSAB (1, res^2, NCH) of exact BRDF samples for a Ward material of roughness alpha."""
    rng = np.random.default_rng(seed)
    sums = jnp.asarray(hbsab.empty(1, cfg.res))
    left = cfg.n_samples
    while left > 0:
        n = min(cfg.batch, left)
        left -= n
        wi, wo = random_pairs(rng, cfg.batch, cfg.distance_m, cfg.baseline_m)
        valid = np.arange(cfg.batch) < n
        val = ward_brdf(cfg.rho_d, cfg.rho_s, jnp.float32(alpha), jnp.asarray(wi), jnp.asarray(wo))
        sums = hbsab.update(sums, jnp.zeros(cfg.batch, jnp.int32), jnp.asarray(wi), jnp.asarray(wo),
                            val, jnp.asarray(valid), res=cfg.res, min_cos=cfg.min_cos)
    return np.asarray(sums)


def run(alphas: np.ndarray | None = None, cfg: Sim51Config = Sim51Config(), seed: int = 0,
        fit_cfg: FitConfig | None = None) -> list[dict]:
    """Rows {alpha, alpha_paper, err_paper, alpha_bistatic, err_bistatic} (relative errors)."""
    alphas = np.round(np.arange(0.05, 0.7501, 0.05), 4) if alphas is None else np.asarray(alphas)
    base = fit_cfg or FitConfig(w_min=1e-3, min_entries=8)
    rows = []
    for k, a in enumerate(alphas):
        sums = jnp.asarray(fill_buffer(float(a), cfg, seed + k)[0])
        out = {"alpha": float(a)}
        for name, bist in (("paper", False), ("bistatic", True)):
            r = fit(sums, FitConfig(**{**base.__dict__, "bistatic": bist}))
            out[f"alpha_{name}"] = float(r["alpha"])
            out[f"err_{name}"] = abs(float(r["alpha"]) - a) / a
        rows.append(out)
    return rows
