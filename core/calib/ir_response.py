"""IR response curve and emitter intensity distribution from a white sheet (paper §6).

The sensor model (docs/architecture.md): a white Lambertian sheet point at emitter
distance d_e with incidence cos_i receives ``x = g cos_i / d_e^2``, with the emitter gain
``g = (t + 3.4) / 57.7`` and ``t ~ Gamma(k, theta)``; the camera reports
``counts = bg + c x^gamma``. So for the right gamma

    s = (counts - bg)^(1/gamma) d_e^2 / cos_i = c^(1/gamma) g

has the same distribution at every distance. Brute force, as the paper: gamma on a grid
makes the median of s the same at all distances; then (k, theta) on a grid makes the
histogram of ``t = 57.7 s / c^(1/gamma) - 3.4`` match Gamma(k, theta), with c^(1/gamma)
tied to the mean of s (E[g] = (k theta + 3.4) / 57.7).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .emitter_gain import EmitterGrid

T_SHIFT, T_SCALE = 3.4, 57.7


@dataclass
class SheetView:
    """One emitter-on IR frame of the sheet: counts (M,) at pixels the sheet fills and their
    geometry factor r = d_e^2 / cos_i (M,) (m^2); distance_m is the sheet's median depth;
    cells (M,) int64 the emitter-gain cell of each pixel's sheet point (when asked for),
    else (0,)."""

    counts: np.ndarray
    r: np.ndarray
    distance_m: float
    cells: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane n . p = off through points (M, 3), refit on 1 cm inliers; n faces the camera."""
    for _ in range(2):
        c = points.mean(0)
        n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
        res = np.abs((points - c) @ n)
        keep = res < 0.01
        if keep.sum() < 100 or keep.all():
            break
        points = points[keep]
    if n @ c > 0:  # the camera at the origin is on the normal's side
        n = -n
    return n, float(n @ c)


def sheet_view(ir: np.ndarray, depth_m: np.ndarray, K_ir: np.ndarray, K_depth: np.ndarray,
               emitter_m: np.ndarray, frame: str = "", step: int = 2, grid: EmitterGrid | None = None) -> SheetView:
    """Fit the sheet's plane to the depth frame and intersect every ``step``-th IR pixel's ray
    with it; with ``grid``, also the emitter-gain cell of each kept sheet point."""
    hd, wd = depth_m.shape
    rr, cc = np.mgrid[0:hd:step, 0:wd:step]
    z = depth_m[rr, cc]
    ok = z > 0
    if ok.sum() < 500:
        raise ValueError(f"calibration frame {frame}: the sheet fills too few depth pixels ({int(ok.sum())})")
    P = np.stack([(cc[ok] - K_depth[0, 2]) / K_depth[0, 0] * z[ok], (rr[ok] - K_depth[1, 2]) / K_depth[1, 1] * z[ok],
                  z[ok]], 1)
    n, off = _plane(P)
    h, w = ir.shape
    rows, cols = np.mgrid[0:h:step, 0:w:step]
    ray = np.stack([(cols - K_ir[0, 2]) / K_ir[0, 0], (rows - K_ir[1, 2]) / K_ir[1, 1], np.ones(cols.shape)], -1)
    t = off / (ray @ n)
    p = ray * t[..., None]
    # The depth frame must see the sheet there too (no holes, no sheet edge).
    cd = np.rint(p[..., 0] / p[..., 2] * K_depth[0, 0] + K_depth[0, 2]).astype(np.int64)
    rd = np.rint(p[..., 1] / p[..., 2] * K_depth[1, 1] + K_depth[1, 2]).astype(np.int64)
    inside = (t > 0) & (cd >= 0) & (cd < wd) & (rd >= 0) & (rd < hd)
    dm = np.zeros(t.shape)
    dm[inside] = depth_m[rd[inside], cd[inside]]
    good = inside & (dm > 0) & (np.abs(dm - p[..., 2]) < 0.02)
    to_e = np.asarray(emitter_m, np.float64) - p[good]
    d_e = np.linalg.norm(to_e, axis=1)
    cos_i = (to_e @ n) / d_e
    keep = cos_i > 0.2
    cells = grid.cells(-to_e[keep]) if grid is not None else np.zeros(0, np.int64)
    return SheetView(ir[rows, cols][good][keep].astype(np.float64), (d_e ** 2 / cos_i)[keep],
                     float(np.median(p[good][:, 2])), cells)


def sheet_s(view: SheetView, bg: float, gamma: float) -> np.ndarray:
    """s = (counts - bg)^(1/gamma) r (M,) of a view: c^(1/gamma) g plus the sensor's noise."""
    y = view.counts - bg
    return np.sign(y) * np.abs(y) ** (1.0 / gamma) * view.r


def gamma_by_stationarity(views: list[SheetView], bg: float, step: float = 0.001
                          ) -> tuple[float, np.ndarray, np.ndarray]:
    """The gamma in [0.5, 1.5] whose s has the same median at every distance, to ``step``:
    (gamma, the gammas tried (G,), their cost (G,)). The cost, the variance of the views'
    log medians, is smooth in gamma: a 0.01 grid, then ``step`` within 0.01 of its best,
    tries 122 gammas where one 0.001 grid tries 1001 (100 s for 60 views at 2 px)."""
    if len({round(v.distance_m, 2) for v in views}) < 2:
        raise ValueError("IR response: the sheet must be seen at two or more distances")

    def cost(grid):
        # median(s) = median((counts - bg)^(1/gamma) r), per view
        return np.array([np.var([np.median(np.log(np.maximum(sheet_s(v, bg, g), 1e-12))) for v in views])
                         for g in grid])

    coarse = np.round(np.arange(0.50, 1.5001, 0.01), 4)
    c_coarse = cost(coarse)
    best = coarse[np.argmin(c_coarse)]
    fine = np.round(np.arange(best - 0.01, best + 0.01 + step / 2, step), 4)
    fine = fine[(fine >= 0.5) & (fine <= 1.5)]
    grid = np.concatenate([coarse, fine])
    c = np.concatenate([c_coarse, cost(fine)])
    order = np.argsort(grid, kind="stable")
    return float(grid[np.argmin(c)]), grid[order], c[order]


def _gamma_cdf(t: np.ndarray, k: np.ndarray, theta: np.ndarray, terms: int = 120) -> np.ndarray:
    """Regularised lower incomplete gamma P(k, t / theta) by its power series (broadcast).

    P(k, x) = x^k e^-x / Gamma(k + 1) * sum_n x^n / ((k + 1) ... (k + n)); exact bin
    masses keep a diverging pdf (k < 1) from putting more than all the mass in a bin.
    """
    x = np.maximum(np.asarray(t, np.float64) / theta, 0.0)
    k = np.broadcast_to(k, x.shape) if np.ndim(k) else np.full(x.shape, float(k))
    term = np.ones(x.shape)
    total = np.ones(x.shape)
    for n in range(1, terms):
        term = term * x / (k + n)
        total += term
    lg = np.vectorize(math.lgamma)(k + 1.0)
    with np.errstate(divide="ignore"):
        logp = k * np.log(np.where(x > 0, x, 1.0)) - x - lg + np.log(total)
    return np.where(x > 0, np.minimum(np.exp(logp), 1.0), 0.0)


def _model_hist(k: np.ndarray, theta: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin probabilities (..., B) of u = (t + 3.4) / (k theta + 3.4), t ~ Gamma(k, theta)."""
    m = (k * theta + T_SHIFT)[..., None]
    cdf = _gamma_cdf(m * edges - T_SHIFT, k[..., None], theta[..., None])
    return np.diff(cdf, axis=-1)


def _blur(edges: np.ndarray, sigma_rel: float) -> np.ndarray:
    """(B, B) matrix that spreads bin b' over bins b with sigma = sigma_rel * sqrt(u_b'),
    the sensor noise (shot noise dominated) seen in u."""
    c = (edges[:-1] + edges[1:]) / 2
    if sigma_rel <= 0:
        return np.eye(len(c))
    sd = sigma_rel * np.sqrt(np.maximum(c, 1e-6))[None, :]
    G = np.exp(-0.5 * ((c[:, None] - c[None, :]) / sd) ** 2)
    return G / G.sum(0, keepdims=True)


def shifted_gamma_fit(s: np.ndarray, n_bins: int = 80) -> tuple[float, float, float, float]:
    """Brute-force (k, theta) of s = a (t + 3.4), t ~ Gamma(k, theta), a tied to the mean of s,
    with the sensor noise as a third searched parameter (its blur of the distribution's
    sharp lower edge would otherwise read as a larger k).

    Returns (k, theta, a, noise sigma in u at u = 1). The score is the binned likelihood of
    u = s / mean(s) under the model's u = (t + 3.4) / (k theta + 3.4), blurred.
    """
    s = np.asarray(s, np.float64)
    s = s[np.isfinite(s)]
    u = s / s.mean()
    edges = np.linspace(0.0, float(np.quantile(u, 0.999)), n_bins + 1)
    emp = np.histogram(u, edges)[0] / len(u)
    blurs = {sr: _blur(edges, sr) for sr in np.round(np.arange(0.0, 0.1001, 0.01), 3)}

    def search(k_grid, th_grid, sigmas):
        K, TH = np.meshgrid(k_grid, th_grid, indexing="ij")
        model = _model_hist(K, TH, edges)
        best = (np.inf, 0.0, 0.0, 0.0)
        for sr in sigmas:
            q = model @ blurs[sr].T
            score = -(emp * np.log(np.maximum(q, 1e-9))).sum(-1)
            i, j = np.unravel_index(np.argmin(score), score.shape)
            if score[i, j] < best[0]:
                best = (float(score[i, j]), float(K[i, j]), float(TH[i, j]), float(sr))
        return best

    _, k, th, sr = search(np.arange(0.8, 3.001, 0.04), np.arange(1.0, 5.001, 0.04), list(blurs))
    _, k, th, sr = search(np.arange(k - 0.08, k + 0.0801, 0.01), np.arange(th - 0.08, th + 0.0801, 0.01),
                          [x for x in blurs if abs(x - sr) < 0.015])
    k, th = round(k, 3), round(th, 3)
    return k, th, float(s.mean() / (k * th + T_SHIFT)), sr


@dataclass
class IrResponse:
    gamma: float
    k: float
    theta: float
    gain_c: float


def calibrate_response(views: list[SheetView], bg: float, max_saturated: float = 0.002,
                       saturation: float = 1023.0) -> IrResponse:
    """gamma by stationarity over all views, (k, theta, c) from views with few saturated pixels."""
    gamma, _, _ = gamma_by_stationarity(views, bg)
    clean = [v for v in views if np.mean(v.counts >= saturation) <= max_saturated]
    if not clean:
        raise ValueError("IR response: every view of the sheet saturates; record it from farther away")
    # The nearest clean distance has the best signal to noise for the distribution's shape.
    near = min(round(v.distance_m, 2) for v in clean)
    s = np.concatenate([sheet_s(v, bg, gamma) for v in clean if round(v.distance_m, 2) <= near + 0.05])
    k, theta, a, _ = shifted_gamma_fit(s)
    # s = c^(1/gamma) g and g = (t + 3.4) / 57.7, so a = c^(1/gamma) / 57.7.
    return IrResponse(gamma, k, theta, float((a * T_SCALE) ** gamma))
