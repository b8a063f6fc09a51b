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

from ..shading.fused import fused_sums
from . import hbsab

ALPHA_MIN, ALPHA_MAX = 0.005, 2.0
_EPS = 1e-12  # the clamp of :mod:`.ward`
PEAK_CAP = 50.0  # the fitted lobe's peak may exceed the samples' range at most this many times


@dataclass(frozen=True)
class FitConfig:
    """w_min: entry weight threshold; diffuse: "min" (paper), "percentile" (at ``percentile`` %)
    or "fit" (a third least-squares parameter);
    bistatic: use the entries' mean q; centroid: place samples at their centroid; subsamples:
    the model of an entry is the lobe averaged over a subsamples^2 grid spanning one entry
    (around the centroid), since its samples spread over the entry (1 = a point model); sat_tol:
    entries where saturated samples hold more than this share of the weight are censored
    samples, a lower bound (the model is penalised only below it), the others two-sided
    samples of the average with the clipped samples at their clipped value; grid: alphas
    (0.01 .. 1.5) tried for the start; min_entries: fewer samples than this and the fit is
    not run; iters: LM iterations."""

    w_min: float = 1.0
    diffuse: str = "min"
    percentile: float = 5.0
    bistatic: bool = False
    centroid: bool = True
    subsamples: int = 4
    sat_tol: float = 0.05
    min_entries: int = 12
    iters: int = 40
    grid: int = 64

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
    """BRDF samples of one buffer (E, NCH): mask (two-sided samples), low (censored samples:
    lower bounds), weight, value, q, each (E,), and cos_h (E, s^2) of the entry's subsample grid.

    The value is the average with clipped samples at their clipped value (``v_low``): with
    none clipped the plain average, with a few a slightly low one, and with many a bound.
    """
    a = hbsab.averages(sums)
    heavy = a["w_all"] > cfg.w_min
    mask = heavy & (a["sat"] <= cfg.sat_tol)
    low = heavy & ~mask
    res = int(round(sums.shape[-2] ** 0.5))
    uv = a["uv"] if cfg.centroid else jnp.asarray(hbsab.entry_centres(res))
    cos_h = hbsab.entry_subsamples(uv, int(cfg.subsamples), res)[..., 2]
    return {"mask": mask, "low": low, "w": jnp.where(heavy, a["w_all"], 0.0), "v": a["v_low"], "q": a["q"],
            "cos_h": cos_h}


def diffuse_level(v: jnp.ndarray, mask: jnp.ndarray, cfg: FitConfig) -> jnp.ndarray:
    """Minimum (or low percentile) of the masked values v (E,); 0 when nothing is masked."""
    n = jnp.sum(mask)
    s = jnp.sort(jnp.where(mask, v, jnp.inf))
    if cfg.diffuse == "min":
        k = jnp.zeros((), jnp.int32)
    else:
        k = jnp.floor(cfg.percentile / 100.0 * jnp.maximum(n - 1, 0)).astype(jnp.int32)
    return jnp.where(n > 0, s[k], 0.0)


def _lobe_factors(cos_h: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The alpha-free parts of :func:`.ward.ward_lobe_h` at wi = wo (cos_io = cos_h^2),
    tan^2(theta_h) and 1 / (4 pi sqrt(cos_io)), so that f(alpha) = exp(-tan^2 / alpha^2)
    / alpha^2 * root: computed once per fit instead of at every alpha tried."""
    c2 = jnp.maximum(cos_h * cos_h, _EPS)
    return jnp.maximum(1.0 - c2, 0.0) / c2, 1.0 / (4.0 * jnp.pi * jnp.sqrt(jnp.maximum(cos_h * cos_h, _EPS)))


def _lobe(tan2: jnp.ndarray, root: jnp.ndarray, alpha) -> jnp.ndarray:
    """f(alpha) from :func:`_lobe_factors` (s^2, E), at alpha (...) broadcast in front."""
    inv_a2 = 1.0 / (alpha * alpha)
    return jnp.exp(-tan2 * inv_a2) * inv_a2 * root


def _scale_and_level(w: jnp.ndarray, f: jnp.ndarray, v: jnp.ndarray, rho_max) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Weighted least squares of v ~ d + rho f over the last axis (w, v (E,), f (..., E)):
    rho in [0, rho_max] and d, each (...). rho and d enter linearly, so for a given lobe
    shape they have a closed form."""
    sff, sf, svf = fused_sums([w * f * f, w * f, w * v * f])
    sv, s1 = jnp.sum(w * v), jnp.maximum(jnp.sum(w), 1e-30)
    det = sff * s1 - sf * sf
    rho = jnp.where(det > 0, (svf * s1 - sf * sv) / jnp.where(det > 0, det, 1.0), 0.0)
    rho = jnp.clip(rho, 0.0, rho_max)
    return rho, (sv - rho * sf) / s1


def _fit_one(sums: jnp.ndarray, cfg: FitConfig, start: jnp.ndarray | None = None) -> dict[str, jnp.ndarray]:
    s = samples(sums, cfg)
    mask, low, w, v = s["mask"], s["low"], s["w"], s["v"]
    free = cfg.diffuse == "fit"
    d0 = diffuse_level(v, mask, cfg) if not free else jnp.float32(0.0)
    q = s["q"] if cfg.bistatic else jnp.ones_like(v)
    # (s^2, E): the subsample axis leads, so its mean is a sum of rows.
    tan2, root = _lobe_factors(s["cos_h"].T)
    lobe = partial(_lobe, tan2, root)

    def model(p):
        """Model (E,) and its Jacobian as columns (alpha, rho_s, diffuse), each (E,); the
        diffuse column is zero unless it is fitted. d f / d alpha = f (2 tan^2 / alpha^3 - 2 / alpha)."""
        f = lobe(p[0])
        fm = f.mean(0) * q
        d_alpha = (p[1] * f * (2.0 * tan2 / (p[0] ** 3) - 2.0 / p[0])).mean(0) * q
        return p[2] + p[1] * fm, (d_alpha, fm, jnp.full(v.shape, float(free)))

    fixed = jnp.diag(jnp.array([0.0, 0.0, 0.0 if free else 1.0]))

    def weights(m):
        """Weights (..., E) of the entries that count at model m: the two-sided samples, and the
        bounds that m falls below (a censored sample above its bound costs nothing)."""
        return jnp.where(mask | (low & (m < v)), w, 0.0)

    def normal_eq(p):
        """J^T W J + fixed (3, 3), J^T W r (3,) and the cost sum W r^2 at p, as one fused reduction."""
        m, J = model(p)
        wa = weights(m)
        r = v - m
        pairs = [(k, l) for k in range(3) for l in range(k, 3)]
        got = fused_sums([wa * J[k] * J[l] for k, l in pairs] + [wa * Jk * r for Jk in J] + [wa * r * r])
        A = jnp.zeros((3, 3)).at[tuple(zip(*pairs))].set(jnp.stack(got[:6]))
        return A + jnp.triu(A, 1).T + fixed, jnp.stack(got[6:9]), got[9]

    # A lobe may peak above the highest sample or bound (a clipped peak is only bounded) but
    # not by orders of magnitude: that would be a spike fitted to a single entry.
    span = jnp.max(jnp.where(mask | low, v, -jnp.inf)) - jnp.min(jnp.where(mask, v, jnp.inf))
    span = jnp.where(jnp.isfinite(span), jnp.maximum(span, 1e-12), 1.0)

    def rho_cap(alpha):
        return PEAK_CAP * span * 4.0 * jnp.pi * alpha * alpha

    w_two = jnp.where(mask, w, 0.0)   # the closed form of the start sees the two-sided samples only
    if start is None:
        # Start from the best of a grid in alpha, rho_s (and a free diffuse) in closed form:
        # they enter linearly.
        alpha_grid = jnp.asarray(np.geomspace(0.01, 1.5, cfg.grid), jnp.float32)
        f_grid = lobe(alpha_grid[:, None, None]).mean(1) * q
        if free:
            rho_g, d_g = _scale_and_level(w_two, f_grid, v, rho_cap(alpha_grid))
        else:
            sff, sf, svf = fused_sums([w_two * f_grid * f_grid, w_two * f_grid, w_two * v * f_grid])
            rho_g = jnp.clip((svf - d0 * sf) / jnp.maximum(sff, 1e-30), 0.0, rho_cap(alpha_grid))
            d_g = jnp.full_like(rho_g, d0)
        m_grid = d_g[:, None] + rho_g[:, None] * f_grid
        c_grid = jnp.sum(weights(m_grid) * (v - m_grid) ** 2, -1)
        k0 = jnp.argmin(c_grid)
        p0 = jnp.stack([alpha_grid[k0], rho_g[k0], d_g[k0]])
    else:
        # A refit from an earlier solution, moved inside the bounds the steps keep.
        a_s = jnp.clip(start[0], ALPHA_MIN, ALPHA_MAX)
        p0 = jnp.stack([a_s, jnp.clip(start[1], 0.0, rho_cap(a_s)), start[2] if free else d0])

    def lm_step(_, state):
        # The normal equations at p ride along: each iteration evaluates the model once, at pn.
        p, lam, c, A, g = state
        dp = jnp.linalg.solve(A + lam * jnp.diag(jnp.diag(A) + 1e-30), g)
        # alpha stays in range and rho_s non-negative: a lobe is never fitted upside down.
        a_n = jnp.clip(p[0] + dp[0], ALPHA_MIN, ALPHA_MAX)
        pn = (p + dp).at[0].set(a_n).at[1].set(jnp.clip(p[1] + dp[1], 0.0, rho_cap(a_n)))
        An, gn, cn = normal_eq(pn)
        better = jnp.isfinite(cn) & (cn < c)
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return pick(pn, p), pick(lam * 0.3, lam * 4.0), pick(cn, c), pick(An, A), pick(gn, g)

    A0, g0, c0 = normal_eq(p0)
    p, _, c, A, _ = jax.lax.fori_loop(0, cfg.iters, lm_step, (p0, jnp.float32(1e-3), c0, A0, g0))
    n = jnp.sum(mask)
    n_par = 3 if free else 2
    cov = jnp.linalg.inv(A) * (c / jnp.maximum(n - n_par, 1))
    wsum = jnp.maximum(jnp.sum(w_two), 1e-30)
    sigma = jnp.sqrt(jnp.maximum(cov[0, 0], 0.0))
    held = ((n >= cfg.min_entries) & (p[1] > 0) & (p[0] > ALPHA_MIN * 1.01) & (p[0] < ALPHA_MAX * 0.99)
            & jnp.isfinite(sigma))
    at_cap = p[1] >= rho_cap(p[0]) * 0.99
    return {"alpha": p[0], "rho_s": p[1], "diffuse": p[2], "alpha_sigma": sigma,
            "rms": jnp.sqrt(c / wsum), "n_samples": n, "ok": held & ~at_cap, "at_cap": held & at_cap}


@partial(jax.jit, static_argnames=("cfg",))
def fit(sums: jnp.ndarray, cfg: FitConfig = FitConfig()) -> dict[str, jnp.ndarray]:
    """Fit one buffer (E, NCH). Returns scalars: alpha, rho_s (in the buffer's value units),
    diffuse (the subtracted level), alpha_sigma (1-sigma from the Gauss-Newton covariance
    scaled by the residual), rms (weighted residual), n_samples, ok (enough samples, a
    positive specular, alpha inside its range and the peak under PEAK_CAP), at_cap (all
    of that but the peak on the cap: see :func:`cluster_ok`)."""
    return _fit_one(sums, cfg)


@partial(jax.jit, static_argnames=("cfg",))
def fit_many(sums: jnp.ndarray, cfg: FitConfig = FitConfig()) -> dict[str, jnp.ndarray]:
    """:func:`fit` vmapped over buffers (K, E, NCH); every output is (K,)."""
    return jax.vmap(lambda s: _fit_one(s, cfg))(sums)


@partial(jax.jit, static_argnames=("cfg",))
def fit_many_from(sums: jnp.ndarray, start: jnp.ndarray, cfg: FitConfig = FitConfig()) -> dict[str, jnp.ndarray]:
    """:func:`fit_many` started at ``start`` (K, 3) = (alpha, rho_s, diffuse) instead of the
    alpha grid: the refit of buffers that changed little since their last fit, in
    ``cfg.iters`` LM steps (a free diffuse starts at start[:, 2], a fixed one is the buffer's)."""
    return jax.vmap(lambda s, p: _fit_one(s, cfg, p))(sums, start)


def _pow2_padded(sums: np.ndarray) -> jnp.ndarray:
    """Buffers (K, E, NCH) with empty ones appended up to a power of two: few compiled
    shapes as K changes, and an empty buffer fits nothing and costs nothing."""
    k = len(sums)
    pad = np.zeros((1 << max(0, int(np.ceil(np.log2(max(k, 1))))),) + tuple(sums.shape[1:]), np.float32)
    pad[:k] = sums
    return jnp.asarray(pad)


def fit_batch(sums: np.ndarray, cfg: FitConfig = FitConfig(), start: np.ndarray | None = None
              ) -> dict[str, np.ndarray]:
    """:func:`fit_many` over (K, E, NCH) padded to a power of two, or :func:`fit_many_from`
    when a start (K, 3) is given (the padding rows start at its first row); numpy outputs (K,)."""
    pad = _pow2_padded(sums)
    if start is None:
        got = fit_many(pad, cfg)
    else:
        st = np.repeat(np.asarray(start, np.float32)[:1], pad.shape[0], 0)
        st[:len(sums)] = start
        got = fit_many_from(pad, jnp.asarray(st), cfg)
    return {name: np.asarray(v)[:len(sums)] for name, v in got.items()}


def cluster_ok(r: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(ok, at_cap), each (K,) bool, of clusters' fits ``r`` (:func:`fit_batch`): a cluster's
    alpha stands also where its lobe's peak rests on the cap. The cap keeps a node's quick
    fit from narrowing onto noise; a cluster pools many nodes, and one whose highlight's
    core is censored or unseen (a glossy lobe) reads its alpha from the flanks, high at
    worst (flanks beyond 8 degrees only: 0.071 for 0.05) and often right (three-materials
    seed 1: 0.046 for 0.05). Refusing it would leave the default alpha in the asset."""
    at_cap = np.asarray(r["at_cap"], bool)
    return np.asarray(r["ok"], bool) | at_cap, at_cap


SHARED_STEPS = 5      # reweightings of the censored bounds in a fixed-alpha fit
SHARED_GRID = 9       # alphas per level of the shared fit's two-level search
SHARED_RANGE = 1.6    # the first level spans alpha0 / this .. alpha0 * this


def _cost_at_alpha(sums: jnp.ndarray, cfg: FitConfig, alpha: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """One buffer (E, NCH) at a fixed alpha: the weighted cost of its best own scale and
    level (v ~ d + rho f, rho >= 0), the censored samples as bounds (reweighted
    SHARED_STEPS times: a bound counts while the model is below it), and the entries that
    count. A buffer with no samples costs 0."""
    s = samples(sums, cfg)
    mask, low, w, v = s["mask"], s["low"], s["w"], s["v"]
    q = s["q"] if cfg.bistatic else jnp.ones_like(v)
    tan2, root = _lobe_factors(s["cos_h"].T)
    f = _lobe(tan2, root, alpha).mean(0) * q
    wa = jnp.where(mask, w, 0.0)
    for _ in range(SHARED_STEPS + 1):
        rho, d = _scale_and_level(wa, f, v, jnp.inf)
        m = d + rho * f
        wa = jnp.where(mask | (low & (m < v)), w, 0.0)
    return jnp.sum(wa * (v - m) ** 2), jnp.sum(wa > 0)


@partial(jax.jit, static_argnames=("cfg",))
def _shared_costs(sums: jnp.ndarray, alphas: jnp.ndarray, cfg: FitConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Summed over buffers (L, E, NCH): cost and counted entries at each alpha (G,), each (G,)."""
    c, n = jax.vmap(lambda a: jax.vmap(lambda b: _cost_at_alpha(b, cfg, a))(sums))(alphas)
    return c.sum(1), n.sum(1)


def fit_shared_alpha(sums: np.ndarray, alpha0: float, cfg: FitConfig = FitConfig()) -> tuple[float, float]:
    """One alpha for several buffers (L, E, NCH) of one material, each with its own scale and
    diffuse level: the alpha of least summed cost (:func:`_cost_at_alpha`), searched on a log
    grid of SHARED_GRID alphas over alpha0 / SHARED_RANGE .. alpha0 * SHARED_RANGE, then as
    many around the best, then a parabola through the best three. Returns (alpha,
    alpha_sigma), the sigma from the cost's curvature in log alpha scaled by the residual
    variance per entry (1 + 2 L parameters); (alpha0, inf) when the cost does not curve up
    around its least value (the buffers do not tell alphas apart).

    Pooling the buffers first (:func:`fit` of their sum) lets one level and scale stand for
    all, and where those differ between the buffers (the diffuse albedo varies inside a
    material, a node sees only the tail of its lobe) the pooled shape is not a Ward lobe:
    docs/reflectometry.md has the figures.
    """
    L = len(sums)
    pad = _pow2_padded(sums)
    lo, hi = np.log(alpha0 / SHARED_RANGE), np.log(alpha0 * SHARED_RANGE)
    for _ in range(2):
        x = np.linspace(lo, hi, SHARED_GRID)
        c, n = (np.asarray(t, np.float64) for t in _shared_costs(pad, jnp.asarray(np.exp(x), jnp.float32), cfg))
        i = int(np.clip(np.argmin(c), 1, SHARED_GRID - 2))
        lo, hi = x[i - 1], x[i + 1]
    h = x[1] - x[0]
    y0, y1, y2 = c[i - 1:i + 2]
    curv = (y0 - 2 * y1 + y2) / (h * h)
    if not curv > 0:
        return float(alpha0), float("inf")
    t = float(np.clip(0.5 * (y0 - y2) / (y0 - 2 * y1 + y2), -1.0, 1.0))
    alpha = float(np.exp(x[i] + t * h))
    var = c.min() / max(float(n[i]) - (1 + 2 * L), 1.0)
    return float(np.clip(alpha, ALPHA_MIN, ALPHA_MAX)), alpha * float(np.sqrt(2.0 * var / curv))
