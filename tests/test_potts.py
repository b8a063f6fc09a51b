import numpy as np
import pytest

from appfusion.core.brdf import brdf_cut, potts
from appfusion.core.brdf.fit import FitConfig

from test_brdf_cut import _accuracy, _lobe_buffer, _scanned


def _chain(n):
    return np.stack([np.arange(n - 1), np.arange(1, n)], 1)


def test_solve_is_exact_on_a_chain():
    # Ends pinned to 0 and 1, the middle weakly preferring one label: one boundary, next
    # to the end whose label the middle does not prefer (belief propagation is exact on a tree).
    D = np.zeros((10, 2))
    D[0], D[9] = [0.0, 100.0], [100.0, 0.0]
    D[1:9] = [0.1, 0.0]
    np.testing.assert_array_equal(potts.solve(D, _chain(10), beta=1.0), [0] + [1] * 9)
    D[1:9] = [0.0, 0.1]
    np.testing.assert_array_equal(potts.solve(D, _chain(10), beta=1.0), [0] * 9 + [1])
    # Without edges each node takes its own best label.
    np.testing.assert_array_equal(potts.solve(D, np.zeros((0, 2), np.int64), beta=1.0), D.argmin(1))


@pytest.mark.parametrize("own, want", [(3.5, 0), (4.5, 1)])
def test_a_leaf_follows_its_neighbours_unless_its_samples_outweigh_them(own, want):
    # A centre joined to four leaves that hold label 0: it pays beta = 1 per differing
    # neighbour, so it keeps its own best label 1 only when that saves more than 4.
    D = np.array([[own, 0.0]] + [[0.0, potts.PINNED]] * 4)
    edges = np.array([[0, j] for j in range(1, 5)])
    assert potts.solve(D, edges, beta=1.0)[0] == want


def test_costs_count_only_telling_samples_and_pin_what_must_not_move():
    chi = np.array([[0.0, 0.5, 9.0],     # best and second-best differ by 0.5: noise
                    [0.0, 3.0, 9.0],     # they differ by 3: its samples count
                    [2.0, 0.0, 9.0],
                    [0.0, 5.0, 9.0]])
    n = np.array([50, 50, 2, 50])        # the third leaf has too few samples
    labels = np.array([1, 0, 0, 0])
    fixed = np.array([False, False, False, True])
    allowed = np.array([True, True, False])
    D = potts.costs(chi, n, labels, fixed, allowed, keep=1.0, min_chi=1.0)
    np.testing.assert_allclose(D[0, :2], [1.0, 0.0])                 # keep only
    np.testing.assert_allclose(D[1, :2], [0.0, 3.0 + 1.0])           # chi + keep
    np.testing.assert_allclose(D[2, :2], [0.0, 1.0])
    assert np.all(D[:3, 2] >= potts.PINNED)                           # label 2 may not be joined
    assert D[3, 0] == 0.0 and np.all(D[3, 1:] >= potts.PINNED)        # a fixed leaf keeps its label


@pytest.mark.parametrize("block", [2, 1024])
def test_leaf_edges_join_nearest_neighbours(block):
    x = np.array([0.0, 1.0, 3.0, 4.0, 6.0, 7.0])
    c = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    np.testing.assert_array_equal(potts.leaf_edges(c, 1, block=block), [[0, 1], [2, 3], [4, 5]])
    assert len(potts.leaf_edges(c, 2, block=block)) > 3
    assert potts.leaf_edges(c[:1], 8).shape == (0, 2)


def test_smoothing_mends_scrambled_labels_and_leaves_the_fits_alone():
    tree, sums, truth, cfg = _scanned()
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    plain = brdf_cut.refresh(tree, sums, 2, cfg, fc, restart=True)
    last = brdf_cut.refresh(tree, sums, 2, cfg, fc, restart=True, last=True)
    pooled = plain.leaf_pool > 0
    np.testing.assert_array_equal(last.leaf_label[pooled], plain.leaf_label[pooled])
    np.testing.assert_array_equal(last.alpha, plain.alpha)
    acc_plain, _ = _accuracy(plain.labels, truth)
    acc_last, _ = _accuracy(last.labels, truth)
    assert acc_last >= acc_plain - 0.005
    # Scramble a third of the leaves the fits do not pool: smoothing puts them back.
    rng = np.random.default_rng(3)
    free = np.flatnonzero(~pooled)
    bad = plain.leaf_label.copy()
    hit = rng.choice(free, len(free) // 3, replace=False)
    bad[hit] = 1 - bad[hit]
    acc_bad, _ = _accuracy(bad[tree.leaf_of_point], truth)
    mended = brdf_cut.smooth_labels(tree, sums, bad, plain.leaf_pool, plain.alpha, plain.ok, cfg, fc)
    acc_mended, _ = _accuracy(mended[tree.leaf_of_point], truth)
    assert acc_bad < acc_plain - 0.1 and acc_mended > acc_plain - 0.02, (acc_bad, acc_mended, acc_plain)
    # Off: the labels are the cut's.
    off = brdf_cut.refresh(tree, sums, 2, brdf_cut.CutConfig(**{**cfg.__dict__, "smooth": 0.0}), fc,
                           restart=True, last=True)
    np.testing.assert_array_equal(off.leaf_label, plain.leaf_label)


def test_leaf_chi_tells_lobes_apart_only_beyond_the_band():
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    bufs = np.stack([_lobe_buffer(0.12, 40, noise=0.001, seed=s) for s in range(3)])
    chi, n = brdf_cut.leaf_chi(bufs, np.array([0.12, 0.16, 0.4]), fc, 2.0, block=2)
    assert np.all(n > 100) and np.all(chi[:, 0] == 0.0)
    assert np.all(chi[:, 1] > 5.0) and np.all(chi[:, 2] > chi[:, 1])
    # The band of 0.16 reaches down to 0.12 at 1 / 1.333: the two can no longer be told
    # apart, while 0.4 (0.3 at its band's edge) still can.
    chi_b, _ = brdf_cut.leaf_chi(bufs, np.array([0.12, 0.16, 0.4]), fc, 2.0, band=0.16 / 0.12 - 1.0)
    assert np.all(chi_b[:, 1] < 1e-3) and np.all(chi_b[:, 2] > 5.0)
