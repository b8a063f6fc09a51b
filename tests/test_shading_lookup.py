"""Known-answer tests for the jax sphere-map look-ups and the Haar transform."""
import numpy as np
import jax.numpy as jnp

from appfusion.core.sphere_map import hemi_to_square, sphere_to_squares, texel_index
from appfusion.core.shading.sphere_lookup import (hemi_uv, pad_squares, sphere_bilinear, sphere_texel_of,
                                                  tangent_frames, texel_directions)
from appfusion.core.shading.wavelet import haar2d, ihaar2d


def _dirs(n, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def test_hemi_uv_and_texel_match_sphere_map():
    d = _dirs(2000)
    assert np.allclose(np.asarray(hemi_uv(jnp.asarray(d))), hemi_to_square(d), atol=1e-6)
    face, uv = sphere_to_squares(d)
    want = face * 32 * 32 + texel_index(uv, 32)
    got = np.asarray(sphere_texel_of(jnp.asarray(d), 32))
    assert (got == want).mean() > 0.999  # float32 vs float64 only at texel edges


def test_bilinear_reproduces_texels_and_is_continuous_over_the_equator():
    res = 16
    dirs = texel_directions(res)
    grid = np.concatenate([dirs, dirs[..., :1] * 0 + 1.0], -1)  # channels x, y, z, 1
    pad = jnp.asarray(pad_squares(grid))
    got = np.asarray(sphere_bilinear(pad, jnp.asarray(dirs.reshape(-1, 3))))
    assert np.allclose(got, grid.reshape(-1, 4), atol=1e-5)
    # Just above and just below the equator read nearly the same value.
    e = _dirs(500, 1)
    e[:, 2] = 0.0
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    up, dn = e.copy(), e.copy()
    up[:, 2], dn[:, 2] = 1e-4, -1e-4
    a = np.asarray(sphere_bilinear(pad, jnp.asarray(up)))
    b = np.asarray(sphere_bilinear(pad, jnp.asarray(dn)))
    assert np.abs(a - b).max() < 1e-3
    # A linear function of direction is read back within a texel's curvature.
    d = _dirs(500, 2)
    v = np.asarray(sphere_bilinear(pad, jnp.asarray(d)))[:, :3]
    assert np.abs(v - d).max() < 0.08


def test_tangent_frames_are_orthonormal_with_n_last():
    n = _dirs(300, 3)
    F = np.asarray(tangent_frames(jnp.asarray(n)))
    assert np.allclose(np.einsum("mki,mkj->mij", F, F), np.eye(3), atol=1e-5)
    assert np.allclose(F[..., 2], n, atol=1e-6)


def test_haar_is_orthonormal_and_invertible():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 3, 16, 16)).astype(np.float32)
    ca, cb = np.asarray(haar2d(a)), np.asarray(haar2d(b))
    assert np.allclose((ca * cb).sum((-1, -2)), (a * b).sum((-1, -2)), rtol=1e-4)
    assert np.allclose(np.asarray(ihaar2d(ca)), a, atol=1e-5)
    # A constant square has only its scaling coefficient, = mean * side.
    c = np.asarray(haar2d(np.full((8, 8), 2.0, np.float32)))
    assert np.isclose(c[0, 0], 16.0) and np.allclose(c.reshape(-1)[1:], 0)
