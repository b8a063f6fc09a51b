from functools import lru_cache

import jax.numpy as jnp
import numpy as np

from appfusion.core.brdf import hbsab, sim51
from appfusion.core.brdf.fit import FitConfig, cluster_ok, diffuse_level, fit, fit_many, fit_shared_alpha
from appfusion.core.brdf.ward import ward_brdf

RES = 32


BATCH = 100_000


@lru_cache(maxsize=None)
def _noisy_buffer(alpha, n, rel_noise, seed, rho_d=0.3, rho_s=0.2, clip=np.inf, speckle_k=0.0):
    """Kinect-like samples with multiplicative speckle noise, one buffer (E, NCH): normal
    of relative sd ``rel_noise``, or Gamma of shape ``speckle_k`` and mean 1 (the emitter's
    pattern); values above ``clip`` read as ``clip`` and are flagged, like a clipped sensor."""
    rng = np.random.default_rng(seed)
    s = jnp.asarray(hbsab.empty(1, RES))
    for start in range(0, n, BATCH):
        wi, wo = sim51.random_pairs(rng, BATCH, 0.5, 0.075)
        val = np.asarray(ward_brdf(rho_d, rho_s, jnp.float32(alpha), jnp.asarray(wi), jnp.asarray(wo)))
        gain = rng.gamma(speckle_k, 1.0 / speckle_k, BATCH) if speckle_k else 1.0 + rel_noise * rng.normal(size=BATCH)
        val = val * gain.astype(np.float32)
        valid = np.arange(BATCH) < n - start
        s = hbsab.update(s, jnp.zeros(BATCH, jnp.int32), jnp.asarray(wi), jnp.asarray(wo),
                         jnp.asarray(np.minimum(val, clip)), jnp.asarray(valid), res=RES, min_cos=0.15,
                         saturated=jnp.asarray(val >= clip))
    return s[0]


def test_noise_free_recovers_alpha_and_rho():
    cfg = sim51.Sim51Config(res=RES, n_samples=300_000, batch=BATCH)
    for a in (0.08, 0.3):
        r = fit(jnp.asarray(sim51.fill_buffer(a, cfg)[0]), FitConfig(w_min=1e-3, diffuse="fit", bistatic=True))
        assert bool(r["ok"])
        assert abs(float(r["alpha"]) - a) / a < 5e-3
        assert abs(float(r["rho_s"]) - cfg.rho_s) / cfg.rho_s < 0.02
        assert abs(float(r["diffuse"]) - cfg.rho_d / np.pi) < 1e-4


def test_noisy_fit_sigma_and_vmapped_batch():
    bufs = jnp.stack([_noisy_buffer(0.15, 100_000, 0.45, 1), _noisy_buffer(0.4, 200_000, 0.45, 2)])
    cfg = FitConfig(w_min=5.0, diffuse="fit")
    many = fit_many(bufs, cfg)
    for k, a in enumerate((0.15, 0.4)):
        one = fit(bufs[k], cfg)
        assert np.isclose(float(one["alpha"]), float(many["alpha"][k]), rtol=1e-4)
        err = abs(float(many["alpha"][k]) - a)
        assert err / a < 0.05
        sig = float(many["alpha_sigma"][k])
        assert 0 < sig < 0.05 and err < 5 * sig + 2e-3
        assert float(many["rms"][k]) > 0


def test_diffuse_min_is_biased_by_noise_percentile_less_fit_least():
    buf = _noisy_buffer(0.4, 200_000, 0.45, 2)
    true_d = 0.3 / np.pi
    got = {d: fit(buf, FitConfig(w_min=5.0, diffuse=d)) for d in ("min", "percentile", "fit")}
    err = {d: abs(float(r["diffuse"]) - true_d) for d, r in got.items()}
    assert float(got["min"]["diffuse"]) < float(got["percentile"]["diffuse"]) < true_d
    assert err["fit"] < err["percentile"] < err["min"] and err["fit"] < 2e-3
    # A diffuse level set too low leaves a pedestal that the fit reads as a broader lobe.
    assert float(got["min"]["alpha"]) > float(got["percentile"]["alpha"]) > 0.4
    assert abs(float(got["fit"]["alpha"]) - 0.4) < 0.02


def test_diffuse_level_known_answer():
    v = jnp.asarray([5.0, 1.0, 3.0, 2.0, 4.0, -9.0])
    m = jnp.asarray([True, True, True, True, True, False])
    assert float(diffuse_level(v, m, FitConfig())) == 1.0
    assert float(diffuse_level(v, m, FitConfig(diffuse="percentile", percentile=50.0))) == 3.0
    assert float(diffuse_level(v, jnp.zeros(6, bool), FitConfig())) == 0.0


def test_too_few_samples_is_not_ok():
    buf = _noisy_buffer(0.2, 300, 0.0, 4)
    r = fit(buf, FitConfig(w_min=5.0, diffuse="fit"))
    assert not bool(r["ok"]) and int(r["n_samples"]) < 12


def test_clipped_samples_are_censored_not_dropped():
    # A sharp lobe whose peak clips at under half its height (as on the virtual Kinect's
    # glossy material): averages without the clipped samples are low where the lobe is
    # high, and the lobe reads broad.
    alpha = 0.06
    buf = _noisy_buffer(alpha, 1_000_000, 0.0, 7, rho_d=0.3, rho_s=0.3, clip=3.0, speckle_k=1.6)
    assert float(hbsab.averages(buf)["sat"].max()) > 0.5
    cfg = FitConfig(w_min=5.0, diffuse="fit")
    censored = fit(buf, cfg)
    unmarked = fit(buf.at[:, hbsab.WS:].set(0.0), cfg)
    assert bool(censored["ok"]) and abs(float(censored["alpha"]) - alpha) / alpha < 0.03
    assert (float(unmarked["alpha"]) - alpha) / alpha > 0.2


def _node_buffer(alpha, rho_d, rho_s, min_half_deg, seed, rel_noise=0.0, n=60_000):
    """One node of a material, (E, NCH): it sees its lobe only farther than min_half_deg from
    its normal (a node off the highlight sees the tail), with its own diffuse and scale."""
    rng = np.random.default_rng(seed)
    wi, wo = sim51.random_pairs(rng, 4 * n, 0.5, 0.075)
    h = wi + wo
    keep = h[:, 2] / np.linalg.norm(h, axis=1) < np.cos(np.radians(min_half_deg))
    wi, wo = wi[keep][:n], wo[keep][:n]
    val = np.asarray(ward_brdf(rho_d, rho_s, jnp.float32(alpha), jnp.asarray(wi), jnp.asarray(wo)))
    val = val * (1.0 + rel_noise * rng.normal(size=len(val))).astype(np.float32)
    s = hbsab.update(jnp.asarray(hbsab.empty(1, RES)), jnp.zeros(len(val), jnp.int32), jnp.asarray(wi),
                     jnp.asarray(wo), jnp.asarray(val), jnp.ones(len(val), bool), res=RES, min_cos=0.15,
                     saturated=jnp.zeros(len(val), bool))
    return np.asarray(s[0])


def test_shared_alpha_is_exact_where_the_pooled_buffer_is_not_a_lobe():
    cfg = FitConfig(w_min=5.0, diffuse="fit", bistatic=True)
    for alpha in (0.1, 0.3):
        nodes = np.stack([_node_buffer(alpha, 0.2, 0.2, 0, 1), _node_buffer(alpha, 0.35, 0.2, 12, 2),
                          _node_buffer(alpha, 0.5, 0.2, 20, 3)])
        pooled = float(fit(jnp.asarray(nodes.sum(0)), cfg)["alpha"])
        shared, sigma = fit_shared_alpha(nodes, pooled, cfg)
        assert abs(pooled / alpha - 1) > 0.04          # three diffuse levels under one lobe
        assert abs(shared / alpha - 1) < 0.005 and sigma < 0.01 * alpha


def test_shared_alpha_with_noise_and_other_scales():
    cfg = FitConfig(w_min=5.0, diffuse="fit", bistatic=True)
    nodes = np.stack([_node_buffer(0.5, 0.2, 0.2, 0, 1, 0.3), _node_buffer(0.5, 0.5, 0.1, 12, 2, 0.3),
                      _node_buffer(0.5, 0.35, 0.3, 20, 3, 0.3), np.zeros_like(_node_buffer(0.5, 0.2, 0.2, 0, 4))])
    pooled = float(fit(jnp.asarray(nodes.sum(0)), cfg)["alpha"])
    shared, sigma = fit_shared_alpha(nodes, pooled, cfg)      # an empty node costs nothing
    assert abs(pooled / 0.5 - 1) > 0.1
    assert abs(shared / 0.5 - 1) < 0.01 and 0 < sigma < 0.02
    # buffers with no samples do not tell alphas apart: the start comes back, undetermined
    assert fit_shared_alpha(np.zeros_like(nodes[:2]), 0.3, cfg) == (0.3, float("inf"))


def test_a_lobe_seen_only_on_its_flanks_rests_on_the_cap_and_a_cluster_keeps_it():
    # Beyond 8 degrees of a glossy lobe's centre only, the peak the flanks imply is more than
    # PEAK_CAP times the samples' range: the fit holds it down and alpha reads high.
    flanks = {k: float(v) for k, v in fit(jnp.asarray(_node_buffer(0.05, 0.3, 0.3, 8.0, 0)), FitConfig()).items()}
    assert flanks["at_cap"] == 1.0 and flanks["ok"] == 0.0
    assert 0.05 < flanks["alpha"] < 0.08
    core = {k: float(v) for k, v in fit(jnp.asarray(_node_buffer(0.05, 0.3, 0.3, 4.0, 0)), FitConfig()).items()}
    assert core["at_cap"] == 0.0 and core["ok"] == 1.0
    ok, at_cap = cluster_ok({"ok": np.array([1.0, 0.0, 0.0]), "at_cap": np.array([0.0, 1.0, 0.0])})
    np.testing.assert_array_equal(ok, [True, True, False])
    np.testing.assert_array_equal(at_cap, [False, True, False])
