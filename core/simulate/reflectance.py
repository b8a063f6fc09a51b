"""The simulator's own numpy copy of the paper's BRDF (eq. 1) with the isotropic Ward lobe.

Written independently of ``core/brdf`` on purpose (docs/architecture.md, "Reflectance
models"): the simulator and the solver must not share a mistake.

    f_r = rho_d / pi + rho_s * f_ward(alpha; wi, wo)
    f_ward = exp(-tan^2(theta_h) / alpha^2) / (4 pi alpha^2 sqrt(cos(theta_i) cos(theta_o)))
"""
from __future__ import annotations

import numpy as np


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products along the last axis, (...,) (einsum: far faster than (a * b).sum(-1))."""
    return np.einsum("...k,...k->...", a, b)


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    n = np.sqrt(dot(v, v))[..., None]
    return v / np.where(n > 0, n, 1.0)


def ward(alpha, n: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Isotropic Ward lobe f_ward, (...,); 0 where wi or wo is below the surface.

    alpha: scalar or (...,); n, wi, wo: unit vectors (..., 3), wi and wo pointing away
    from the surface.
    """
    alpha = np.asarray(alpha, np.float64)
    ci, co = dot(n, wi), dot(n, wo)
    h = normalize(wi + wo)
    ch = np.clip(dot(n, h), 1e-9, 1.0)
    tan2 = (1.0 - ch * ch) / (ch * ch)
    ok = (ci > 0) & (co > 0)
    denom = 4.0 * np.pi * alpha ** 2 * np.sqrt(np.where(ok, ci * co, 1.0))
    return np.where(ok, np.exp(-tan2 / alpha ** 2) / denom, 0.0)


def tangent_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t, b), each (..., 3), completing unit normals n (..., 3) to a
    right-handed orthonormal frame (branch-free construction of Duff et al. 2017)."""
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    s = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (s + z)
    b = x * y * a
    t = np.stack([1.0 + s * x * x * a, s * b, -s * x], -1)
    bt = np.stack([b, s + y * y * a, -y], -1)
    return t, bt


def sample_ward(alpha, n: np.ndarray, wo: np.ndarray, u1: np.ndarray, u2: np.ndarray):
    """Importance-sample the Ward lobe through its half vector.

    tan^2(theta_h) = -alpha^2 ln(u1), phi_h = 2 pi u2, wi = reflect(wo, h); the pdf of h is
    exp(-tan^2/alpha^2) / (pi alpha^2 cos^3 theta_h) and of wi that over 4 (wo . h).
    alpha, n, wo broadcast against u1, u2 (..., S). Returns (wi (..., S, 3),
    weight (..., S), pdf_wi (..., S)) with weight = f_ward cos(theta_i) / pdf_wi, which is
    (wo . h) cos^3(theta_h) sqrt(cos theta_i / cos theta_o), 0 below the surface.
    """
    alpha = np.asarray(alpha, np.float64)[..., None]
    n_, wo_ = n[..., None, :], wo[..., None, :]
    t, b = tangent_frame(n)
    tan2 = -alpha ** 2 * np.log(np.clip(u1, 1e-12, 1.0))
    cth = 1.0 / np.sqrt(1.0 + tan2)
    sth = np.sqrt(np.clip(1.0 - cth * cth, 0.0, 1.0))
    phi = 2.0 * np.pi * u2
    h = (t[..., None, :] * (sth * np.cos(phi))[..., None] + b[..., None, :] * (sth * np.sin(phi))[..., None]
         + n_ * cth[..., None])
    oh = dot(wo_, h)
    wi = 2.0 * oh[..., None] * h - wo_
    ci = dot(n_, wi)
    co = dot(n, wo)[..., None]
    ok = (ci > 0) & (oh > 0) & (co > 0)
    weight = np.where(ok, oh * cth ** 3 * np.sqrt(np.where(ok, ci / np.where(co > 0, co, 1.0), 0.0)), 0.0)
    pdf_h = np.exp(-tan2 / alpha ** 2) / (np.pi * alpha ** 2 * cth ** 3)
    pdf = pdf_h / (4.0 * np.where(oh > 1e-9, oh, 1e-9))
    return wi, weight, pdf
