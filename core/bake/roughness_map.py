"""Ward (α, ρs) -> Principled BSDF parameters: roughness fitted so the GGX lobe matches Ward's.

The target is the paper's specular term ``ρs · f_ward(α)`` (eq. 1). The model is what
Cycles 5.0 evaluates for Principled's dielectric specular with ``distribution = 'GGX'``
(``kernel/svm/closure.h``, ``kernel/closure/bsdf_microfacet.h`` in the bpy wheel):
GGX D with α_GGX = Roughness², height-correlated Smith G = 1 / (1 + Λ(i) + Λ(o)), and
the real dielectric Fresnel at the IOR whose F0 is ``0.08 · Specular IOR Level``
(IOR kept at 1.5) times ``Specular Tint``.

- Roughness: for each Ward α (and ρs, since the Fresnel curve's shape depends on F0),
  the GGX α whose lobe shape matches Ward's best (``_fit_one``). It comes out at
  0.96–0.99·sqrt(α) for α ≤ 0.1, and 0.9–1.2·sqrt(α) above (more for small ρs).
- ρs: F0 = ρs (largest channel), i.e. Specular IOR Level = ρs / 0.08, Specular Tint =
  ρs_rgb / max. Both lobes then peak equally at normal incidence. Fitting F0 to the
  albedo instead came out at ≈ 0.55 ρs and lost 5–9 dB on highlights.
- Base Color = ρd, unchanged: Principled scales its diffuse layer by (1 − E_spec), and
  with F0 = ρs that loss is what its lobe adds back, so the frontal sum matches Ward's.

docs/asset.md has the render comparison behind each choice. Principled always rises to
F90 = 1 at grazing angles while Ward's albedo falls as ≈ cos θo, so a sphere's rim is
brighter in Cycles than in the Ward model whatever the mapping.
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
ALPHA_GRID = np.geomspace(0.01, 1.0, 17)
RHO_S_GRID = np.geomspace(0.002, 0.6, 9)


@dataclass
class PrincipledParams:
    """Per-input arrays: roughness (...), specular_ior_level (...), ior (scalar),
    specular_tint (..., 3), f0 (...)."""

    roughness: np.ndarray
    specular_ior_level: np.ndarray
    ior: float
    specular_tint: np.ndarray
    f0: np.ndarray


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

def _fit_one(alpha: float, rho_s: float) -> tuple[float, float]:
    """(roughness, shape residual) for one Ward (α, ρs), at F0 = ρs.

    The shapes compared are, per view, the distribution of reflected light over light
    directions, each lobe normalised by its own albedo, over the views of a sphere's
    visible disk. A plain least-squares fit of the radiance is ruled instead by the
    grazing views, where GGX's peak grows as F(θo)/cos θo while Ward's stays flat.
    """
    s = _samples(alpha)
    n_view = int(s.view.max()) + 1
    dw = s.w_light

    def per_view(x):
        return np.bincount(s.view, x * dw, minlength=n_view)

    ward = ward_lobe(alpha, s.cos_i, s.cos_o, s.tan2_h) * s.cos_i
    p_ward = ward / per_view(ward)[s.view]
    fresnel = fresnel_dielectric(s.cos_ih, rho_s)

    def shape_error(ag: float) -> float:
        g = ggx_lobe_no_fresnel(ag, s.cos_i, s.cos_o, s.tan2_h, s.cos_h) * fresnel * s.cos_i
        p = g / per_view(g)[s.view]
        return float((s.w_view * dw * (p - p_ward) ** 2).sum())

    # Golden-section search on log α_GGX around α_Ward.
    lo, hi = np.log(alpha * 0.3), np.log(min(alpha * 3.0, 1.0))
    g = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    e1, e2 = shape_error(np.exp(x1)), shape_error(np.exp(x2))
    for _ in range(26):
        if e1 < e2:
            hi, x2, e2 = x2, x1, e1
            x1 = hi - g * (hi - lo)
            e1 = shape_error(np.exp(x1))
        else:
            lo, x1, e1 = x1, x2, e2
            x2 = lo + g * (hi - lo)
            e2 = shape_error(np.exp(x2))
    ag = float(np.exp(0.5 * (lo + hi)))
    resid = np.sqrt(shape_error(ag) / float((s.w_view * dw * p_ward ** 2).sum()))
    return float(np.sqrt(ag)), float(resid)


TABLE_PATH = Path(__file__).with_name("ward_principled_fit.json")
_TABLE_KEYS = ("roughness", "residual")


def compute_fit_table() -> dict[str, np.ndarray]:
    """The fit over ALPHA_GRID × RHO_S_GRID: roughness and residual, each (17, 9).
    About 10 s; ``python -m appfusion.core.bake.roughness_map`` stores it in TABLE_PATH."""
    out = {k: np.zeros((len(ALPHA_GRID), len(RHO_S_GRID))) for k in _TABLE_KEYS}
    for i, a in enumerate(ALPHA_GRID):
        for j, r in enumerate(RHO_S_GRID):
            out["roughness"][i, j], out["residual"][i, j] = _fit_one(a, r)
    return out


@functools.lru_cache(maxsize=1)
def fit_table() -> dict[str, np.ndarray]:
    """The stored fit (computed afresh if the file is missing)."""
    if TABLE_PATH.is_file():
        raw = json.loads(TABLE_PATH.read_text())
        if not (np.allclose(raw["alpha_grid"], ALPHA_GRID) and np.allclose(raw["rho_s_grid"], RHO_S_GRID)):
            raise ValueError(f"{TABLE_PATH}: grid differs from the code's; regenerate it "
                             f"(python -m appfusion.core.bake.roughness_map)")
        out = {k: np.asarray(raw[k], np.float64) for k in _TABLE_KEYS}
    else:
        out = compute_fit_table()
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
    rough = _lookup("roughness", a, np.where(lit, rho, RHO_S_GRID[0]))
    tint = np.where(lit[..., None], rho_rgb / np.where(lit, rho, 1.0)[..., None], 1.0)
    return PrincipledParams(np.clip(rough, 0.0, 1.0), rho / (2.0 * F0_BASE), IOR_BASE, tint, rho)

if __name__ == "__main__":
    table = compute_fit_table()
    doc = {"note": "Ward (alpha, rho_s) -> Principled GGX fit; rows alpha_grid, columns rho_s_grid",
           "alpha_grid": ALPHA_GRID.tolist(), "rho_s_grid": RHO_S_GRID.tolist()}
    doc.update({k: np.round(table[k], 6).tolist() for k in _TABLE_KEYS})
    TABLE_PATH.write_text(json.dumps(doc) + "\n")
    print(f"wrote {TABLE_PATH}")
