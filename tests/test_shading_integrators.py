"""The integrators of eq. 4: exact known answers, haar and fast against exact."""
import numpy as np
import pytest

from appfusion.core.shading.environment import env_texels
from appfusion.core.shading.fast import split_peaks
from appfusion.core.shading.integrator import make_integrator
from appfusion.core.shading.procedural_env import office
from appfusion.core.shading.sphere_lookup import texel_directions

ALPHAS = np.array([0.05, 0.2, 0.5], np.float32)


def _queries(m, seed=0, min_cos=0.3):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    v = rng.normal(size=(m, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where((v * n).sum(1, keepdims=True) < 0, -v, v)
    k = (v * n).sum(1) > min_cos
    return n[k].astype(np.float32), v[k].astype(np.float32)


@pytest.fixture(scope="module")
def env():
    return office(64)


def test_exact_known_answers():
    d = texel_directions(64)
    white = np.ones((2, 64, 64, 3), np.float32)
    # L = max(z, 0) in channel 0: D(+z) = 1/pi int z^2 dw over the upper hemisphere = 2/3.
    lin = white.copy()
    lin[..., 0] = np.maximum(d[..., 2], 0)
    ex = make_integrator("exact", white, ALPHAS)
    n = np.array([[0, 0, 1.0], [1.0, 0, 0]], np.float32)
    assert np.allclose(np.asarray(ex.diffuse(n)), 1.0, atol=2e-3)
    exl = make_integrator("exact", lin, ALPHAS)
    assert np.isclose(float(exl.diffuse(n)[0, 0]), 2 / 3, atol=3e-3)
    # Under white light S is the lobe's directional albedo: below 1, falling with alpha;
    # a back-facing view gives 0.
    s = np.asarray(ex.specular(np.repeat(n[:1], 3, 0), np.repeat(n[:1], 3, 0), np.arange(3)))[:, 0]
    assert 0.97 < s[0] < 1.0 and s[0] > s[1] > s[2] > 0.5
    assert float(ex.specular(n[:1], -n[:1], np.array([0]))[0, 0]) == 0.0


def test_fast_close_to_exact(env):
    ex, fa = make_integrator("exact", env, ALPHAS), make_integrator("fast", env, ALPHAS)
    n, v = _queries(400)
    De, Df = np.asarray(ex.diffuse(n)), np.asarray(fa.diffuse(n))
    assert np.mean(np.abs(Df - De) / De) < 0.005
    for k in range(len(ALPHAS)):
        c = np.full(len(n), k)
        Se, Sf = np.asarray(ex.specular(n, v, c)), np.asarray(fa.specular(n, v, c))
        rel = np.abs(Sf - Se).sum(1) / Se.sum(1)
        assert rel.mean() < 0.02, (ALPHAS[k], rel.mean())
        # The lamps' edges: sampled alone (no split-off peaks) alpha 0.05 reads p99 11 % here.
        assert np.percentile(rel, 99) < 0.05, (ALPHAS[k], np.percentile(rel, 99))
    assert fa.nbytes < 2e6


def test_fast_gives_rows_facing_away_zero_and_leaves_the_others_as_they_were(env):
    """Rows facing away from their view are sorted last and not computed (a caller pads its
    blocks with them): S there is 0, and the other rows read what they read alone."""
    fa = make_integrator("fast", env, ALPHAS)
    n, v = _queries(300, seed=4)
    c = np.arange(len(n)) % len(ALPHAS)
    alone = np.asarray(fa.specular(n, v, c))
    front = np.arange(0, 3 * len(n), 3)
    nn, vv, cc = np.repeat(n, 3, 0), np.repeat(-v, 3, 0), np.repeat(c, 3)
    vv[front] = v
    mixed = np.asarray(fa.specular(nn, vv, cc))
    np.testing.assert_allclose(mixed[front], alone, rtol=1e-5, atol=1e-7)
    assert np.all(np.delete(mixed, front, 0) == 0.0)


def test_split_peaks_known_answer():
    env = np.full((2, 16, 16, 3), 0.5, np.float32)
    env[0, 3:5, 7:9] = [40.0, 20.0, 10.0]      # a 2 x 2 lamp, 4 texels of 512
    clipped, peaks = split_peaks(env)
    # The threshold is 4 x the 90th percentile of the luminance (0.5): the lamp keeps its
    # colour at luminance 2, and the excess over it is its 4 texels, nothing else.
    assert np.allclose(clipped[0, 3:5, 7:9], np.float32([40, 20, 10]) * 2.0 / (70 / 3), rtol=1e-5)
    assert np.isclose(clipped.mean(-1).max(), 2.0) and np.allclose(clipped[1], 0.5)
    assert peaks.dirs.shape == (4, 3)
    excess_l_dw = np.asarray(peaks.radiance * peaks.d_omega[:, None]).sum(0)
    full, cut = env_texels(env), env_texels(clipped)
    total = np.asarray(full.radiance * full.d_omega[:, None]).sum(0)
    kept = np.asarray(cut.radiance * cut.d_omega[:, None]).sum(0)
    assert np.allclose(kept + excess_l_dw, total, rtol=1e-5)
    assert split_peaks(np.ones((2, 16, 16, 3), np.float32))[1].dirs.shape == (0, 3)


def test_haar_full_coefficients_track_exact(env):
    ex = make_integrator("exact", env, ALPHAS[1:])
    ha = make_integrator("haar", env, ALPHAS[1:], normal_res=16, local_res=32, view_res=16, top_k=1024)
    n, v = _queries(300, 1)
    assert np.allclose(np.asarray(ha.diffuse(n)), np.asarray(ex.diffuse(n)), rtol=0.02)
    for k in range(2):
        c = np.full(len(n), k)
        Se, Sh = np.asarray(ex.specular(n, v, c)), np.asarray(ha.specular(n, v, c))
        assert np.median(np.abs(Sh - Se).sum(1) / Se.sum(1)) < 0.15


def test_bad_arguments_raise(env):
    with pytest.raises(ValueError, match="integrator='nope'"):
        make_integrator("nope", env, ALPHAS)
    with pytest.raises(ValueError, match="alphas"):
        make_integrator("fast", env, [0.1, -1.0])
    with pytest.raises(ValueError, match="env_squares"):
        make_integrator("exact", env[0], ALPHAS)
    with pytest.raises(ValueError, match="top_k"):
        make_integrator("haar", env, ALPHAS, local_res=8, top_k=100)
