"""Known answers for the rho_d histograms and the rho_s running least squares."""
import numpy as np
import pytest

from appfusion.core.appearance.rho_d import N_BINS, RhoDHistogram, ratio_bin
from appfusion.core.appearance.rho_s import RhoSSums, biweight, standard_error


def test_percentile_of_known_samples():
    h = RhoDHistogram.empty(3)
    ratios = np.linspace(0.1, 1.0, 91)  # 10th percentile = 0.19
    for r in ratios:
        h.add(np.array([0, 2]), np.full((2, 3), r))
    rho, seen = h.percentile()
    assert seen.tolist() == [True, False, True]
    assert np.allclose(rho[[0, 2]], 0.19, rtol=0.03)
    assert np.all(rho[1] == 0) and np.all(np.isfinite(rho))
    assert h.seen.tolist() == [91, 0, 91]
    assert h.counts.nbytes == 3 * 3 * N_BINS * 2


def test_percentile_ignores_a_few_highlights_and_outliers():
    h = RhoDHistogram.empty(1)
    rng = np.random.default_rng(0)
    r = np.concatenate([0.4 + 0.01 * rng.standard_normal(60), [0.0, 50.0, 3.0]])
    for x in r:
        h.add(np.array([0]), np.full((1, 3), x))
    rho, _ = h.percentile()
    assert abs(rho[0, 0] - np.quantile(r, 0.1)) < 0.02


def test_trimmed_mean_of_known_samples():
    h = RhoDHistogram.empty(3)
    rng = np.random.default_rng(2)
    r = rng.uniform(0.3, 0.5, 400)          # interquartile mean 0.4
    for x in r:
        h.add(np.array([0]), np.full((1, 3), x))
    # half the samples at 0.2, half at 0.6, each in one bin: the trim cuts whole bins' shares
    for x in [0.2] * 50 + [0.6] * 50:
        h.add(np.array([2]), np.full((1, 3), x))
    rho, seen = h.trimmed_mean(0.25)
    assert seen.tolist() == [True, False, True] and np.all(rho[1] == 0)
    assert np.allclose(rho[0], 0.4, rtol=0.01)
    # 25 % of each bin's share is cut: the middle holds 25 samples of each, mean 0.4 (bins ~5 % wide)
    assert np.allclose(rho[2], 0.4, rtol=0.03)
    assert np.allclose(h.trimmed_mean(0.0)[0][0], r.mean(), rtol=0.01)
    assert np.array_equal(h.trimmed_mean(0.5)[0], h.percentile(0.5)[0])
    with pytest.raises(ValueError, match="trim"):
        h.trimmed_mean(0.6)


def test_trimmed_mean_leaves_out_highlights_that_pull_the_mean():
    h = RhoDHistogram.empty(1)
    rng = np.random.default_rng(3)
    r = np.concatenate([0.4 * (1 + 0.2 * rng.standard_normal(40)), [1.9, 1.7, 1.5, 0.0]])
    for x in r:
        h.add(np.array([0]), np.full((1, 3), x))
    rho, _ = h.trimmed_mean(0.25)
    assert abs(rho[0, 0] - 0.4) < 0.03 and abs(r.mean() - 0.4) > 0.05


def test_bins_cover_range_and_reject_duplicates():
    assert ratio_bin(np.array([0.0, 1e-9, 1.0, 100.0])).tolist() == [0, 0, ratio_bin(np.array(1.0)), N_BINS - 1]
    with pytest.raises(ValueError, match="ascending"):
        RhoDHistogram.empty(2).add(np.array([1, 1]), np.ones((2, 3)))


def test_counts_saturate_instead_of_wrapping():
    h = RhoDHistogram.empty(1)
    h.counts[0, :, 10] = np.iinfo(np.uint16).max
    h.add(np.array([0]), np.full((1, 3), np.exp2(-8 + 10.5 * 9 / N_BINS)))
    assert np.all(h.counts[0, :, 10] == np.iinfo(np.uint16).max)


def test_rho_s_recovers_known_value_residual_and_clamps():
    rng = np.random.default_rng(1)
    s = RhoSSums.empty(3, 1002)
    for _ in range(5):
        cl = rng.integers(0, 2, 1000)
        S = rng.uniform(0.1, 2.0, (1000, 3))
        truth = np.where(cl[:, None] == 0, 0.3, 0.12)
        y = S * truth + 0.01 * rng.standard_normal((1000, 3))
        s.add(cl, np.arange(1000), S, y)
    s.add(np.array([2, 2]), np.array([1000, 1001]), np.ones((2, 3)), -np.ones((2, 3)))  # an impossible cluster
    rho, rms, clamped, _ = s.solve("pooled")
    assert np.allclose(rho[0], 0.3, atol=2e-3) and np.allclose(rho[1], 0.12, atol=2e-3)
    assert np.allclose(rms[:2], 0.01, rtol=0.1)
    assert np.all(rho[2] == 0) and clamped.tolist() == [0, 0, 3]
    assert s.count.tolist()[2] == 2


def test_biweight_keeps_rho_s_off_the_highlights_the_model_cannot_explain():
    rng = np.random.default_rng(0)
    m = 4000
    S = rng.uniform(0.05, 0.3, (m, 3))
    base = 0.5 * rng.uniform(0.2, 0.4, (m, 3))          # rho_d D
    y = 0.15 * S * (1 + 0.05 * rng.standard_normal((m, 3)))
    sharp = rng.random(m) < 0.05                        # points of a sharper material, mislabelled
    y[sharp] += rng.uniform(1.0, 3.0, (sharp.sum(), 1))
    plain = RhoSSums.empty(1, m)
    plain.add(np.zeros(m, int), np.arange(m), S, y)
    assert plain.solve("pooled")[0][0, 0] > 0.3                 # pulled far up by 5 % of the samples
    w = biweight(y - 0.2 * S, base + 0.2 * S, 1.0)      # residuals against a first, rough estimate
    assert np.all(w[sharp] == 0) and np.median(w[~sharp]) > 0.9
    robust = RhoSSums.empty(1, m)
    robust.add(np.zeros(m, int), np.arange(m), S, y, w)
    np.testing.assert_allclose(robust.solve("pooled")[0][0], 0.15, rtol=0.02)


def test_within_point_rho_s_is_free_of_rho_d_errors():
    # Broad lobes: S has nearly D's shape, so a small error of rho_d (here +-3 % of D per
    # point, biased low by 1 %) moves eq. 8's rho_s far; the within-point estimate reads
    # only how each point's radiance changes with the view.
    rng = np.random.default_rng(2)
    n, views, rho_s = 3000, 4, 0.15
    labels = np.zeros(n, np.int64)
    D = rng.uniform(0.5, 1.0, (n, 1)) * np.ones((1, 3))
    rho_d_err = (-0.01 + 0.03 * rng.standard_normal((n, 3))) * 0.4   # rho_d 0.4, misread
    sums = RhoSSums.empty(1, n)
    for _ in range(views):
        S = D * rng.uniform(0.6, 1.4, (n, 1))            # a broad lobe: S varies mildly with the view
        L = 0.4 * D + rho_s * S + 0.002 * rng.standard_normal((n, 3))
        sums.add(labels, np.arange(n), S, L - D * (0.4 + rho_d_err))
    pooled, _, _, used_p = sums.solve("pooled", labels)
    within, _, _, used_w = sums.solve("within", labels)
    assert not used_p.any() and used_w.all()
    assert np.all(np.abs(pooled[0] / rho_s - 1) > 0.02)
    np.testing.assert_allclose(within[0], rho_s, rtol=0.01)
    cov, var, multi = sums.within(labels)
    assert multi.tolist() == [n] and np.all(var > 0)


def test_within_needs_points_seen_twice_else_falls_back_to_eq8():
    sums = RhoSSums.empty(2, 100)
    S = np.full((100, 3), 0.5)
    labels = np.repeat([0, 1], 50)
    sums.add(labels, np.arange(100), S, 0.2 * S)                  # every point once
    sums.add(labels[:40], np.arange(40), 2 * S[:40], 0.4 * S[:40])  # 40 of cluster 0 twice
    rho, _, _, used = sums.solve("within", labels)
    assert used.tolist() == [True, False]
    np.testing.assert_allclose(rho[:, 0], [0.2, 0.2], rtol=1e-6)
    with pytest.raises(ValueError, match="estimator"):
        sums.solve("median", labels)
    with pytest.raises(ValueError, match="twice"):
        sums.add(labels[:2], np.array([3, 3]), S[:2], S[:2])


def test_standard_error_of_rho_s_matches_the_noise_and_flags_a_cluster_whose_views_agree():
    # Cluster 0: S changes a lot between a point's views; cluster 1: by 2 % only, as where
    # the frames never catch a highlight. Same noise (sigma 0.004) and rho_s (0.25).
    rng = np.random.default_rng(5)
    n, views, sigma, rho_s = 1000, 8, 0.004, 0.25
    labels = np.repeat([0, 1], n // 2)
    base = rng.uniform(0.2, 1.0, (n, 1))
    spread = np.where(labels == 0, 0.8, 0.02)[:, None]
    offset = rng.uniform(0.0, 0.3, (n, 1))                 # each point's rho_d error
    sums = RhoSSums.empty(2, n)
    Ss = []
    for _ in range(views):
        S = base * (1 + spread * rng.uniform(-1, 1, (n, 1))) * np.ones((1, 3))
        Ss.append(S[:, 0])
        sums.add(labels, np.arange(n), S, rho_s * S + offset + sigma * rng.standard_normal((n, 3)))
    rho, _, _, within = sums.solve("within", labels)
    se = standard_error(sums, rho, within, labels)
    Ss = np.stack(Ss, 1)
    for c in (0, 1):
        rows = Ss[labels == c]
        want = sigma / np.sqrt(((rows - rows.mean(1, keepdims=True)) ** 2).sum())
        np.testing.assert_allclose(se[c], want, rtol=0.08)
        assert np.all(np.abs(rho[c] - rho_s) < 4 * se[c])
    assert se[1].min() > 20 * se[0].max()
    # Eq. 8's error where no point-wise offset is left: sigma / sqrt(sum S^2).
    flat = RhoSSums.empty(1, n)
    S = rng.uniform(0.2, 1.0, (n, 3))
    flat.add(np.zeros(n, np.int64), np.arange(n), S, rho_s * S + sigma * rng.standard_normal((n, 3)))
    rho_p, _, _, used = flat.solve("pooled")
    np.testing.assert_allclose(standard_error(flat, rho_p, used, None), sigma / np.sqrt((S * S).sum(0))[None],
                               rtol=0.08)
    # One sample determines nothing.
    one = RhoSSums.empty(1, 1)
    one.add(np.zeros(1, np.int64), np.arange(1), np.ones((1, 3)), np.ones((1, 3)))
    assert np.all(np.isinf(standard_error(one, one.solve("pooled")[0], np.zeros(1, bool), None)))
