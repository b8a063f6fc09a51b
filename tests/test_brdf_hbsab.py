import jax.numpy as jnp
import numpy as np
import pytest

from appfusion.core import sphere_map
from appfusion.core.brdf import hbsab, synth
from appfusion.core.brdf.fusion import fuse_frame, padded_length


def test_octahedral_twins_agree_with_sphere_map():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    uv = sphere_map.hemi_to_square(d)
    np.testing.assert_allclose(np.asarray(hbsab.hemi_to_square(jnp.asarray(d))), uv, atol=1e-6)
    np.testing.assert_allclose(np.asarray(hbsab.square_to_hemi(jnp.asarray(uv))), d, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(hbsab.texel_of(jnp.asarray(uv, jnp.float32), 32)),
                                  sphere_map.texel_index(uv.astype(np.float32), 32))


def test_local_frames_orthonormal_and_continuous():
    rng = np.random.default_rng(2)
    n = rng.normal(size=(300, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    F = hbsab.local_frames(n)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-5)
    assert np.allclose(np.linalg.det(F), 1.0, atol=1e-5)
    np.testing.assert_allclose(F[:, 2], n, atol=1e-6)
    # Nearby normals get nearby tangents (buffers of neighbours can be averaged).
    F2 = hbsab.local_frames(n + 1e-3 * rng.normal(size=n.shape))
    assert np.abs(F2[:, 0] - F[:, 0]).max() < 0.05


def test_update_is_eq3_running_average():
    res = 8
    sums = jnp.asarray(hbsab.empty(2, res))
    wo = np.array([[0, 0, 1.0]] * 3 + [[0.6, 0, 0.8]], np.float32)
    wi = wo.copy()
    vals = np.array([1.0, 2.0, 4.0, 7.0], np.float32)
    buf = np.array([0, 0, 0, 1], np.int32)
    sums = hbsab.update(sums, jnp.asarray(buf), jnp.asarray(wi), jnp.asarray(wo), jnp.asarray(vals),
                        jnp.ones(4, bool), res=res, min_cos=0.1)
    a = hbsab.averages(sums)
    e0 = int(sphere_map.texel_index(sphere_map.hemi_to_square(wo[0]), res))
    # Three samples of weight wo.n = 1 -> v = mean, w = 3 (eq. 3 applied in turn).
    v, w = 0.0, 0.0
    for x in (1.0, 2.0, 4.0):
        v, w = (v * w + x * 1.0) / (w + 1.0), w + 1.0
    assert np.isclose(float(a["v"][0, e0]), v) and np.isclose(float(a["w"][0, e0]), w)
    e1 = int(sphere_map.texel_index(sphere_map.hemi_to_square(wo[3]), res))
    assert np.isclose(float(a["w"][1, e1]), 0.8) and np.isclose(float(a["v"][1, e1]), 7.0)
    assert np.isclose(float(a["q"][1, e1]), 1.0, atol=1e-6)  # wi = wo -> q = 1
    assert float(np.asarray(sums)[..., hbsab.W].sum()) == pytest.approx(3.8)


def test_grazing_nonfinite_and_padding_never_enter():
    res = 8
    sums = jnp.asarray(hbsab.empty(1, res))
    good = np.array([0, 0, 1.0], np.float32)
    graze = np.array([np.sqrt(1 - 0.05**2), 0, 0.05], np.float32)
    wi = np.stack([good, graze, good, good, good, np.full(3, np.nan, np.float32)])
    wo = np.stack([good, good, good, good, good, good])
    vals = np.array([1.0, 5.0, np.nan, np.inf, 3.0, 2.0], np.float32)
    valid = np.array([True, True, True, True, False, True])
    sums = hbsab.update(sums, jnp.zeros(6, jnp.int32), jnp.asarray(wi), jnp.asarray(wo), jnp.asarray(vals),
                        jnp.asarray(valid), res=res, min_cos=0.1)
    s = np.asarray(sums)
    assert np.isfinite(s).all()
    assert np.isclose(s[..., hbsab.W].sum(), 1.0) and np.isclose(s[..., hbsab.WV].sum(), 1.0)


def test_clipped_samples_are_counted_with_their_clipped_value_as_a_bound():
    res = 8
    wo = np.array([[0, 0, 1.0]] * 4, np.float32)
    vals = np.array([1.0, 3.0, 10.0, 10.0], np.float32)
    clipped = np.array([False, False, True, True])
    sums = hbsab.update(jnp.asarray(hbsab.empty(1, res)), jnp.zeros(4, jnp.int32), jnp.asarray(wo),
                        jnp.asarray(wo), jnp.asarray(vals), jnp.ones(4, bool), res=res, min_cos=0.1,
                        saturated=jnp.asarray(clipped))
    a = {k: np.asarray(v)[0] for k, v in hbsab.averages(sums).items()}
    e = int(sphere_map.texel_index(sphere_map.hemi_to_square(wo[0]), res))
    # The average leaves the clipped samples out; the bound counts them at their clipped value.
    assert a["v"][e] == pytest.approx(2.0) and a["w"][e] == pytest.approx(2.0)
    assert a["sat"][e] == pytest.approx(0.5) and a["w_all"][e] == pytest.approx(4.0)
    assert a["v_low"][e] == pytest.approx(6.0)


def test_bistatic_ratio_q():
    # wi, wo at +-20 deg about the normal: h = n, q = cos(0) / sqrt(cos20 cos20) = 1 / cos 20.
    t = np.radians(20)
    wi = np.array([[np.sin(t), 0, np.cos(t)]], np.float32)
    wo = np.array([[-np.sin(t), 0, np.cos(t)]], np.float32)
    sums = hbsab.update(jnp.asarray(hbsab.empty(1, 16)), jnp.zeros(1, jnp.int32), jnp.asarray(wi),
                        jnp.asarray(wo), jnp.ones(1), jnp.ones(1, bool), res=16, min_cos=0.1)
    a = hbsab.averages(sums)
    assert np.isclose(float(a["q"].max()), 1 / np.cos(t), rtol=1e-5)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="res"):
        hbsab.HbsabConfig(res=2)
    with pytest.raises(ValueError, match="min_cos"):
        hbsab.HbsabConfig(min_cos=1.0)


def test_padded_length_steps_up_to_all_points():
    assert padded_length(0, 100_000) == 25_000          # never an empty shape
    assert padded_length(1, 100_000) == 25_000
    assert padded_length(25_000, 100_000) == 25_000
    assert padded_length(25_001, 100_000) == 50_000
    assert padded_length(62_791, 100_000) == 75_000
    assert padded_length(100_000, 100_000) == 100_000
    assert padded_length(2, 3) == 2 and padded_length(3, 3) == 3   # steps of one point
    assert len({padded_length(m, 100_000) for m in range(0, 100_001, 97)}) == 4
    assert padded_length(5, 80, steps=8) == 10


def test_a_frame_fused_at_its_padded_length_adds_what_full_padding_adds():
    P, N = synth.sphere_cap(3000)
    F = hbsab.local_frames(N)
    leaf = jnp.asarray((np.arange(len(P)) % 40).astype(np.int32))
    seen, counts, cam, em = next(synth.ir_frames(P, N, F, np.full(len(P), 0.2, np.float32), 1, seed=2))
    m = len(seen)
    assert 0 < m < len(P)
    out = []
    for n in (len(P), padded_length(m, len(P))):
        idx, cnt = np.zeros(n, np.int32), np.zeros(n, np.float32)
        idx[:m], cnt[:m] = seen, counts
        out.append(np.asarray(fuse_frame(jnp.asarray(hbsab.empty(40, 16)), jnp.asarray(P), jnp.asarray(F), leaf,
                                         jnp.asarray(idx), jnp.asarray(cnt), jnp.asarray(np.arange(n) < m),
                                         jnp.asarray(cam), jnp.asarray(em), jnp.float32(synth.BG),
                                         jnp.float32(synth.GAMMA), res=16, min_cos=0.15, bistatic=True)))
    assert out[1].sum() > 0
    np.testing.assert_array_equal(out[0], out[1])


def test_closest_half_angle_counts_heavy_entries_saturated_ones_too():
    res = 16
    h = np.asarray(hbsab.square_to_hemi(jnp.asarray(hbsab.entry_centres(res))))
    deg = np.degrees(np.arccos(np.clip(h[:, 2], -1, 1)))
    near, far = int(np.argmin(deg)), int(np.argmin(np.abs(deg - 30)))
    sums = np.zeros((4, res * res, hbsab.NCH), np.float32)
    sums[0, far, hbsab.W] = 5.0                       # only the tail
    sums[1, far, hbsab.W] = sums[1, near, hbsab.W] = 5.0
    sums[2, near, hbsab.WS] = 5.0                     # the core, every sample clipped
    sums[3, near, hbsab.W] = 1.0                      # too light to count
    got = hbsab.closest_half_angle_deg(sums, 2.0)
    np.testing.assert_allclose(got, [deg[far], deg[near], deg[near], 90.0], atol=1e-4)
    assert deg[near] < 5 and abs(deg[far] - 30) < 3
