"""The Ward specular lobe (paper eq. 1), its Jacobian, and the anisotropic form, in jax.

Directions are given in the local frame of a surface point (normal = +z), so
``cos(theta) = d[..., 2]``. The isotropic lobe is::

    f_ward = exp(-tan^2(theta_h) / alpha^2) / (4 pi alpha^2 sqrt(cos(theta_i) cos(theta_o)))

and the BRDF is ``rho_d / pi + rho_s * f_ward``. The simulator evaluates its own numpy
copy of this formula on purpose, so keep this one independent of it.
"""
from __future__ import annotations

import jax.numpy as jnp

_EPS = 1e-12


def half_vector(wi: jnp.ndarray, wo: jnp.ndarray) -> jnp.ndarray:
    """Unit half vectors (..., 3) of unit directions wi, wo (..., 3)."""
    h = wi + wo
    return h / jnp.maximum(jnp.linalg.norm(h, axis=-1, keepdims=True), _EPS)


def _tan2(cos_h: jnp.ndarray) -> jnp.ndarray:
    c2 = jnp.maximum(cos_h * cos_h, _EPS)
    return jnp.maximum(1.0 - c2, 0.0) / c2


def ward_lobe_h(alpha: jnp.ndarray, cos_h: jnp.ndarray, cos_io: jnp.ndarray) -> jnp.ndarray:
    """Isotropic lobe from cos(theta_h) and the product cos(theta_i) cos(theta_o) (broadcast)."""
    a2 = alpha * alpha
    return jnp.exp(-_tan2(cos_h) / a2) / (4.0 * jnp.pi * a2 * jnp.sqrt(jnp.maximum(cos_io, _EPS)))


def ward(alpha: jnp.ndarray, wi: jnp.ndarray, wo: jnp.ndarray) -> jnp.ndarray:
    """Isotropic Ward lobe f_ward(alpha; wi, wo), shape of the broadcast of (...,)."""
    h = half_vector(wi, wo)
    return ward_lobe_h(alpha, h[..., 2], wi[..., 2] * wo[..., 2])


def ward_retro(alpha: jnp.ndarray, h: jnp.ndarray) -> jnp.ndarray:
    """The lobe with wi = wo = h (the paper's HBSAB sample), h (..., 3) unit."""
    return ward_lobe_h(alpha, h[..., 2], h[..., 2] * h[..., 2])


def ward_brdf(rho_d: jnp.ndarray, rho_s: jnp.ndarray, alpha: jnp.ndarray,
              wi: jnp.ndarray, wo: jnp.ndarray) -> jnp.ndarray:
    """Full isotropic BRDF rho_d / pi + rho_s f_ward (eq. 1)."""
    return rho_d / jnp.pi + rho_s * ward(alpha, wi, wo)


def ward_specular_and_jacobian(alpha: jnp.ndarray, rho_s: jnp.ndarray, cos_h: jnp.ndarray,
                               cos_io: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Specular term s = rho_s f_ward and its analytic Jacobian.

    alpha, rho_s: scalars (or broadcastable); cos_h, cos_io: (S,).
    Returns s (S,) and J (S, 2) with columns ds/dalpha and ds/drho_s, from
    d f / d alpha = f (2 tan^2 / alpha^3 - 2 / alpha).
    """
    f = ward_lobe_h(alpha, cos_h, cos_io)
    d_alpha = rho_s * f * (2.0 * _tan2(cos_h) / (alpha ** 3) - 2.0 / alpha)
    return rho_s * f, jnp.stack([d_alpha, f], -1)


def ward_aniso(alpha_x: jnp.ndarray, alpha_y: jnp.ndarray, wi: jnp.ndarray, wo: jnp.ndarray) -> jnp.ndarray:
    """Anisotropic Ward lobe with roughness alpha_x along the local x (tangent) axis, alpha_y along y.

    exp(-tan^2(theta_h) (cos^2 phi_h / alpha_x^2 + sin^2 phi_h / alpha_y^2))
        / (4 pi alpha_x alpha_y sqrt(cos_i cos_o));
    equals :func:`ward` when alpha_x = alpha_y.
    """
    h = half_vector(wi, wo)
    hz2 = jnp.maximum(h[..., 2] ** 2, _EPS)
    # tan^2 cos^2 phi = hx^2 / hz^2 and tan^2 sin^2 phi = hy^2 / hz^2.
    expo = (h[..., 0] ** 2 / (alpha_x * alpha_x) + h[..., 1] ** 2 / (alpha_y * alpha_y)) / hz2
    cos_io = jnp.maximum(wi[..., 2] * wo[..., 2], _EPS)
    return jnp.exp(-expo) / (4.0 * jnp.pi * alpha_x * alpha_y * jnp.sqrt(cos_io))
