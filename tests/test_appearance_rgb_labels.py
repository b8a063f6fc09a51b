"""Known answers for the RGB relabelling (core/appearance/rgb_labels.py)."""
import types

import numpy as np
import pytest

from appfusion.core.appearance.rgb_labels import LabelSums, labels_in_use, relabel


def _scene(rng, n=60, frames=12):
    """Two lobes seen over several views: a sharp one (a peak in one view) and a broad one
    (a slow slope). Points 0..n/2 are sharp, the rest broad; each point's rho_d is off by
    its own constant, which the within-point residual must not mind."""
    truth = (np.arange(n) >= n // 2).astype(np.int32)
    rho_s = np.array([[0.3, 0.3, 0.3], [0.2, 0.2, 0.2]])
    offset = rng.uniform(-0.05, 0.05, (n, 1)) * np.ones(3)
    sums = LabelSums.empty(2, n)
    for f in range(frames):
        t = f / (frames - 1)
        peak = np.exp(-((t - rng.uniform(0.3, 0.7, n)) / 0.05) ** 2)       # (n,) sharp lobe per point
        sharp = np.repeat(peak[:, None], 3, 1)
        broad = np.repeat((0.5 + 0.5 * t) * np.ones((n, 1)), 3, 1)
        S = np.stack([sharp, broad])                                        # (K, n, 3)
        y = rho_s[truth] * S[truth, np.arange(n)] + offset + rng.normal(0, 0.002, (n, 3))
        sums.add(np.arange(n), y, S)
    return sums, truth, rho_s


def test_costs_pick_the_lobe_that_made_the_samples_whatever_each_point_s_constant():
    sums, truth, rho_s = _scene(np.random.default_rng(1))
    E = sums.costs(rho_s)
    assert E.shape == (2, len(truth)) and (E >= 0).all()
    np.testing.assert_array_equal(E.argmin(0), truth)
    # the right model leaves only the noise: 3 channels x (12 - 1) dof x 0.002^2
    right = E[truth, np.arange(len(truth))]
    assert np.median(right) < 3 * 11 * 0.002 ** 2 * 2


def test_relabel_moves_only_the_sure_and_seen_points():
    sums, truth, rho_s = _scene(np.random.default_rng(2))
    E = sums.costs(rho_s)
    ir = np.zeros_like(truth)                  # the IR stage called every point sharp
    seen = sums.w.copy()
    seen[:5] = 2                               # too few samples: kept
    out = relabel(ir, E, seen, margin=0.5)
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out[5:], truth[5:])
    np.testing.assert_array_equal(out[:5], ir[:5])
    # a margin no point clears leaves the IR labels
    np.testing.assert_array_equal(relabel(ir, E, seen, margin=1e12), ir)
    # one cluster: nothing to choose
    np.testing.assert_array_equal(relabel(ir, E[:1], seen, margin=0.5), ir)
    with pytest.raises(ValueError, match="margin"):
        relabel(ir, E, seen, margin=0.0)


def test_label_sums_refuse_a_point_twice_in_one_frame_and_round_trip():
    s = LabelSums.empty(2, 4)
    with pytest.raises(ValueError, match="twice"):
        s.add(np.array([1, 1]), np.zeros((2, 3)), np.zeros((2, 2, 3)))
    s.add(np.array([0, 3]), np.ones((2, 3)), np.full((2, 2, 3), 0.5))
    back = LabelSums(**{k: v.copy() for k, v in s.arrays.items()})
    np.testing.assert_array_equal(back.costs(np.ones((2, 3))), s.costs(np.ones((2, 3))))
    assert s.w.tolist() == [1, 0, 0, 1]


def test_labels_in_use_prefers_the_albedo_stage_s_when_it_relabelled():
    refl = types.SimpleNamespace(labels=np.array([0, 1, 1]))
    assert labels_in_use(refl, None).tolist() == [0, 1, 1]
    assert labels_in_use(refl, types.SimpleNamespace(labels=np.zeros(0, np.int32))).tolist() == [0, 1, 1]
    assert labels_in_use(refl, types.SimpleNamespace(labels=np.array([1, 1, 0]))).tolist() == [1, 1, 0]
