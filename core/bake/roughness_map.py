"""Ward (α, ρs) -> Principled BSDF parameters, fitted so the GGX lobe matches the Ward lobe.

The target is the paper's specular term ``ρs · f_ward(α)`` (eq. 1). The model is what
Cycles 5.0 evaluates for Principled's dielectric specular with ``distribution = 'GGX'``
(``kernel/svm/closure.h``, ``kernel/closure/bsdf_microfacet.h`` in the bpy wheel):

- GGX D with α_GGX = Roughness², height-correlated Smith G = 1 / (1 + Λ(i) + Λ(o));
- F = the real dielectric Fresnel at the IOR whose F0 is ``f0 = 0.08 · Specular IOR Level``
  (IOR kept at 1.5), times ``Specular Tint`` at normal incidence;
- the diffuse layer below scaled by (1 − E_spec(θo)), the specular lobe's albedo.

For each Ward α (and ρs, since the Fresnel curve's shape depends on f0), Roughness makes
the shapes of the lobes match (reflected light ``f · cos θi`` over light directions,
normalised per view, compared over the views of a sphere's visible disk), and f0 makes
their energies match (albedo averaged over that disk); see ``_fit_one``. Integration
runs over the half vector, on a grid stretched by α, so the sharp lobes of small α are
resolved as well as the broad ones.

``Base Color = ρd / (1 − Ē)`` undoes the diffuse layering on average (Ē: the GGX lobe's
albedo averaged over the visible disk), since the Ward model adds its lobe on top of an
unattenuated Lambertian term. docs/asset.md has the render comparison that chose this.
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IOR_BASE = 1.5
F0_BASE = ((IOR_BASE - 1.0) / (IOR_BASE + 1.0)) ** 2  # 0.04: Specular IOR Level 0.5

# Table axes: the fit is smooth in both, so a coarse log grid and linear interpolation
# in log space stay well inside the lobe-shape tolerance.
FRONTAL_COS = 0.5  # views whose albedo f0 is fitted to (see _fit_one)
ALPHA_GRID = np.geomspace(0.01, 1.0, 17)
RHO_S_GRID = np.geomspace(0.002, 0.6, 9)


@dataclass
class PrincipledParams:
    """Per-input arrays: roughness (...), specular_ior_level (...), ior (scalar),
    specular_tint (..., 3), f0 (...), base_color_gain (...) (multiply ρd by it)."""

    roughness: np.ndarray
    specular_ior_level: np.ndarray
    ior: float
    specular_tint: np.ndarray
    f0: np.ndarray
    base_color_gain: np.ndarray


# ----------------------------------------------------------------- the two lobes

def ward_lobe(alpha: float, cos_i, cos_o, tan2_h) -> np.ndarray:
    """Isotropic Ward f_ward (architecture.md) from cosines and tan²θh."""
    a2 = alpha * alpha
    return np.exp(-tan2_h / a2) / (4.0 * np.pi * a2 * np.sqrt(cos_i * cos_o))


def fresnel_dielectric(cos_ih, f0) -> np.ndarray:
    """Unpolarised Fresnel reflectance at the IOR with normal-incidence reflectance f0."""
    s = np.sqrt(np.clip(f0, 0.0, 0.99))
    eta = (1.0 + s) / (1.0 - s)
    c = np.abs(cos_ih)
    g2 = eta * eta - 1.0 + c * c
    g = np.sqrt(np.maximum(g2, 0.0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return np.where(g2 > 0, 0.5 * a * a * (1.0 + b * b), 1.0)


def ggx_lobe_no_fresnel(alpha_g: float, cos_i, cos_o, tan2_h, cos_h) -> np.ndarray:
    """D · G / (4 cos θi cos θo) of GGX with height-correlated Smith shadowing."""
    a2 = alpha_g * alpha_g
    d = a2 / (np.pi * cos_h ** 4 * (a2 + tan2_h) ** 2)

    def lam(c):
        t2 = np.maximum(1.0 / (c * c) - 1.0, 0.0)
        return 0.5 * (-1.0 + np.sqrt(1.0 + a2 * t2))

    g = 1.0 / (1.0 + lam(cos_i) + lam(cos_o))
    return d * g / (4.0 * cos_i * cos_o)


# ----------------------------------------------------------------- integration grid

@dataclass
class _Samples:
    cos_i: np.ndarray
    cos_o: np.ndarray
    cos_h: np.ndarray
    tan2_h: np.ndarray
    cos_ih: np.ndarray
    w_light: np.ndarray  # dω_i for each sample
    w_view: np.ndarray   # the view's weight on the visible disk, sums to 1 over views
    view: np.ndarray     # view index per sample


def _samples(alpha: float, n_view: int = 12, n_theta: int = 56, n_phi: int = 48,
             t_max: float = 14.0) -> _Samples:
    """Light directions through half vectors around each view, tan θh = α t, t up to t_max."""
    # Views uniform in cos²θo (equal areas of the disk), midpoints.
    c2 = (np.arange(n_view) + 0.5) / n_view
    cos_o_v = np.sqrt(c2)
    u = (np.arange(n_theta) + 0.5) / n_theta
    tan_h = alpha * t_max * u * u  # dense near the peak
    dtan = alpha * t_max * 2.0 * u / n_theta
    theta_h = np.arctan(tan_h)
    dtheta = dtan / (1.0 + tan_h ** 2)
    phi = (np.arange(n_phi) + 0.5) / n_phi * 2.0 * np.pi
    dphi = 2.0 * np.pi / n_phi
    th, ph, vo = np.meshgrid(theta_h, phi, np.arange(n_view), indexing="ij")
    dth = np.broadcast_to(dtheta[:, None, None], th.shape)
    co = cos_o_v[vo]
    so = np.sqrt(1.0 - co * co)
    h = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    o = np.stack([so, np.zeros_like(so), co], -1)
    oh = (h * o).sum(-1)
    wi = 2.0 * oh[..., None] * h - o
    ci = wi[..., 2]
    ok = (ci > 1e-4) & (oh > 1e-6)
    dw_h = np.sin(th) * dth * dphi
    return _Samples(ci[ok], co[ok], h[..., 2][ok], (tan_h[:, None, None] ** 2 + 0 * th)[ok], oh[ok],
                    (4.0 * oh * dw_h)[ok], np.full(ok.sum(), 1.0 / n_view), vo[ok])


def ward_albedo(alpha: float, n_view: int = 12) -> np.ndarray:
    """Directional albedo ∫ f_ward cos θi dωi at the grid's views (n_view,), cos θo = sqrt((k+.5)/n)."""
    s = _samples(alpha, n_view)
    return np.bincount(s.view, ward_lobe(alpha, s.cos_i, s.cos_o, s.tan2_h) * s.cos_i * s.w_light,
                       minlength=n_view)


# ----------------------------------------------------------------- the fit

def _fit_one(alpha: float, rho_s: float) -> tuple[float, float, float, float]:
    """(roughness, f0, Ē_spec, shape residual) for one Ward (α, ρs).

    Roughness matches the lobe's shape: per view, the distribution of reflected light over
    light directions, each lobe normalised by its own albedo. A plain least-squares fit of
    the radiance instead is ruled by the grazing views, where GGX's peak grows as
    F(θo)/cos θo while Ward's stays flat, and it dims the highlight elsewhere by 10x.
    f0 then matches the albedo per view, least squares over the frontal views (θo ≤ 60°,
    three quarters of a sphere's visible disk). Ward's albedo falls as ≈ cos θo while
    Principled's rises with Fresnel to 1 at grazing (F90 is fixed), so at cos θo = 0.2 the
    two differ 30x whatever f0 is; fitting over the whole disk, or matching the mean
    albedo, lets that rim drive f0 to zero and loses the highlight everywhere else.
    """
    s = _samples(alpha)
    n_view = int(s.view.max()) + 1
    dw = s.w_light

    def per_view(x):
        return np.bincount(s.view, x * dw, minlength=n_view)

    ward = ward_lobe(alpha, s.cos_i, s.cos_o, s.tan2_h) * s.cos_i
    e_ward = per_view(ward)
    frontal = np.bincount(s.view, s.cos_o, minlength=n_view) / np.bincount(s.view, minlength=n_view) >= FRONTAL_COS
    p_ward = ward / e_ward[s.view]

    def ggx(ag: float, f0: float) -> np.ndarray:
        return (ggx_lobe_no_fresnel(ag, s.cos_i, s.cos_o, s.tan2_h, s.cos_h)
                * fresnel_dielectric(s.cos_ih, f0) * s.cos_i)

    def shape_error(ag: float, f0: float) -> float:
        g = ggx(ag, f0)
        p = g / per_view(g)[s.view]
        return float((s.w_view * dw * (p - p_ward) ** 2).sum())

    def albedo_f0(ag: float) -> float:
        # Least squares of the per-view albedos over the disk: E_GGX(θo; f0) is affine in f0
        # at a fixed Fresnel shape, so a secant step per round converges in a few rounds.
        target = rho_s * e_ward[frontal]
        f0 = rho_s
        for _ in range(4):
            e0, e1 = per_view(ggx(ag, f0))[frontal], per_view(ggx(ag, f0 * 1.01 + 1e-6))[frontal]
            a = (e1 - e0) / (f0 * 0.01 + 1e-6)
            b = e0 - a * f0
            f0 = min(max(float((a * (target - b)).sum() / (a * a).sum()), 1e-7), 0.95)
        return f0

    f0 = rho_s
    for _ in range(2):  # the Fresnel curve's shape depends on f0: fit shape, then energy, twice
        lo, hi = np.log(alpha * 0.3), np.log(min(alpha * 3.0, 1.0))
        g = (np.sqrt(5.0) - 1.0) / 2.0
        x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
        e1, e2 = shape_error(np.exp(x1), f0), shape_error(np.exp(x2), f0)
        for _ in range(26):
            if e1 < e2:
                hi, x2, e2 = x2, x1, e1
                x1 = hi - g * (hi - lo)
                e1 = shape_error(np.exp(x1), f0)
            else:
                lo, x1, e1 = x1, x2, e2
                x2 = lo + g * (hi - lo)
                e2 = shape_error(np.exp(x2), f0)
        ag = float(np.exp(0.5 * (lo + hi)))
        f0 = albedo_f0(ag)
    e_spec = float(per_view(ggx(ag, f0)).mean())
    resid = np.sqrt(shape_error(ag, f0) / float((s.w_view * dw * p_ward ** 2).sum()))
    return float(np.sqrt(ag)), f0, e_spec, float(resid)


TABLE_PATH = Path(__file__).with_name("ward_principled_fit.json")
_TABLE_KEYS = ("roughness", "f0", "e_spec", "residual")


def compute_fit_table() -> dict[str, np.ndarray]:
    """The fit over ALPHA_GRID × RHO_S_GRID: roughness, f0, e_spec, residual, each (17, 9).
    About 20 s; ``python -m appfusion.core.bake.roughness_map`` stores it in TABLE_PATH."""
    out = {k: np.zeros((len(ALPHA_GRID), len(RHO_S_GRID))) for k in _TABLE_KEYS}
    for i, a in enumerate(ALPHA_GRID):
        for j, r in enumerate(RHO_S_GRID):
            out["roughness"][i, j], out["f0"][i, j], out["e_spec"][i, j], out["residual"][i, j] = _fit_one(a, r)
    return out


@functools.lru_cache(maxsize=1)
def fit_table() -> dict[str, np.ndarray]:
    """The stored fit (computed afresh if the file is missing), plus f0_ratio = f0 / ρs."""
    if TABLE_PATH.is_file():
        raw = json.loads(TABLE_PATH.read_text())
        if not (np.allclose(raw["alpha_grid"], ALPHA_GRID) and np.allclose(raw["rho_s_grid"], RHO_S_GRID)):
            raise ValueError(f"{TABLE_PATH}: grid differs from the code's; regenerate it "
                             f"(python -m appfusion.core.bake.roughness_map)")
        out = {k: np.asarray(raw[k], np.float64) for k in _TABLE_KEYS}
    else:
        out = compute_fit_table()
    out["f0_ratio"] = out["f0"] / RHO_S_GRID[None, :]
    return out


def _lookup(name: str, alpha: np.ndarray, rho_s: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a table in (log α, log ρs), clamped to the grid."""
    tab = fit_table()[name]
    la, lr = np.log(ALPHA_GRID), np.log(RHO_S_GRID)
    x = np.clip(np.log(np.maximum(alpha, 1e-12)), la[0], la[-1])
    y = np.clip(np.log(np.maximum(rho_s, 1e-12)), lr[0], lr[-1])
    i = np.clip(np.searchsorted(la, x) - 1, 0, len(la) - 2)
    j = np.clip(np.searchsorted(lr, y) - 1, 0, len(lr) - 2)
    tx = (x - la[i]) / (la[i + 1] - la[i])
    ty = (y - lr[j]) / (lr[j + 1] - lr[j])
    return ((1 - tx) * (1 - ty) * tab[i, j] + tx * (1 - ty) * tab[i + 1, j]
            + (1 - tx) * ty * tab[i, j + 1] + tx * ty * tab[i + 1, j + 1])


def ward_to_principled(alpha, rho_s) -> PrincipledParams:
    """Principled parameters for Ward ``alpha (...)`` and RGB ``rho_s (..., 3)``.

    The scalar ρs is the largest channel, so Specular Tint = ρs_rgb / max stays within [0, 1].
    ρs = 0 gives a lobe-free surface (Level 0), with roughness from α alone.
    """
    alpha = np.asarray(alpha, np.float64)
    rho_rgb = np.asarray(rho_s, np.float64)
    if rho_rgb.shape[-1:] != (3,):
        raise ValueError(f"rho_s: expected (..., 3) RGB, got shape {rho_rgb.shape}")
    if np.any(alpha < 0) or np.any(rho_rgb < 0):
        raise ValueError("alpha and rho_s must be non-negative")
    rho = rho_rgb.max(axis=-1)
    a = np.broadcast_to(alpha, rho.shape)
    lit = rho > 0
    rho_q = np.where(lit, rho, RHO_S_GRID[0])
    rough = _lookup("roughness", a, rho_q)
    # f0 is nearly proportional to ρs; interpolating the ratio keeps that exact at the grid's ends.
    f0 = np.where(lit, _lookup("f0_ratio", a, rho_q) * rho, 0.0)
    e_spec = np.where(lit, _lookup("e_spec", a, rho_q) * rho / rho_q, 0.0)
    tint = np.where(lit[..., None], rho_rgb / np.where(lit, rho, 1.0)[..., None], 1.0)
    return PrincipledParams(np.clip(rough, 0.0, 1.0), f0 / (2.0 * F0_BASE), IOR_BASE, tint, f0,
                            1.0 / np.maximum(1.0 - e_spec, 0.05))



if __name__ == "__main__":
    table = compute_fit_table()
    doc = {"note": "Ward (alpha, rho_s) -> Principled GGX fit; rows alpha_grid, columns rho_s_grid",
           "alpha_grid": ALPHA_GRID.tolist(), "rho_s_grid": RHO_S_GRID.tolist()}
    doc.update({k: np.round(table[k], 6).tolist() for k in _TABLE_KEYS})
    TABLE_PATH.write_text(json.dumps(doc) + "\n")
    print(f"wrote {TABLE_PATH}")
