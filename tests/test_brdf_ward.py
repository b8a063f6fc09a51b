import jax
import jax.numpy as jnp
import numpy as np

from appfusion.core.brdf import ward


def _dir(theta, phi=0.0):
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], np.float32)


def test_ward_known_values():
    a = 0.2
    # Mirror configuration at the normal: tan(theta_h) = 0, cos = 1 -> 1 / (4 pi a^2).
    n = _dir(0.0)
    assert np.isclose(float(ward.ward(a, n, n)), 1.0 / (4 * np.pi * a * a), rtol=1e-6)
    # wi = wo at 30 deg: h = wo, tan^2 = 1/3, sqrt(cos cos) = cos 30.
    w = _dir(np.radians(30))
    want = np.exp(-(1 / 3) / a**2) / (4 * np.pi * a**2 * np.cos(np.radians(30)))
    assert np.isclose(float(ward.ward(a, w, w)), want, rtol=1e-5)
    assert np.isclose(float(ward.ward_retro(a, jnp.asarray(w))), want, rtol=1e-5)
    # Bistatic: wi at +20, wo at -20 deg in one plane -> h = normal, sqrt(cos20 cos20) = cos20.
    wi, wo = _dir(np.radians(20), 0.0), _dir(np.radians(20), np.pi)
    assert np.isclose(float(ward.ward(a, wi, wo)), 1 / (4 * np.pi * a * a * np.cos(np.radians(20))), rtol=1e-5)
    full = ward.ward_brdf(0.5, 0.1, a, wi, wo)
    assert np.isclose(float(full), 0.5 / np.pi + 0.1 * float(ward.ward(a, wi, wo)), rtol=1e-6)


def test_jacobian_matches_autodiff():
    cos_h = jnp.asarray(np.cos(np.radians([0.0, 5.0, 12.0, 30.0, 55.0])), jnp.float32)
    cos_io = cos_h * cos_h
    for a in (0.05, 0.2, 0.6):
        s, J = ward.ward_specular_and_jacobian(jnp.float32(a), jnp.float32(0.3), cos_h, cos_io)
        f = lambda al, rs: rs * ward.ward_lobe_h(al, cos_h, cos_io)
        ja = jax.jacfwd(f, argnums=(0, 1))(jnp.float32(a), jnp.float32(0.3))
        np.testing.assert_allclose(np.asarray(J[:, 0]), np.asarray(ja[0]), rtol=2e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(J[:, 1]), np.asarray(ja[1]), rtol=2e-5)
        np.testing.assert_allclose(np.asarray(s), np.asarray(f(a, 0.3)), rtol=1e-5, atol=1e-9)


def test_anisotropic_reduces_to_isotropic_and_stretches():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(200, 3)).astype(np.float32)
    d[:, 2] = np.abs(d[:, 2]) + 0.2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    wi, wo = jnp.asarray(d[:100]), jnp.asarray(d[100:])
    np.testing.assert_allclose(np.asarray(ward.ward_aniso(0.3, 0.3, wi, wo)),
                               np.asarray(ward.ward(0.3, wi, wo)), rtol=1e-5)
    # A half vector tilted along x falls off with alpha_x only.
    h = _dir(np.radians(10), 0.0)
    r = float(ward.ward_aniso(0.1, 0.4, h, h)) / float(ward.ward_aniso(0.1, 0.1, h, h))
    assert np.isclose(r, 0.25, rtol=1e-5)  # same exponent, normalisation 1/(ax ay)
