"""RhoDHistogram.percentile (the two-level search in chunks) against the plain cumulative-sum
reading it replaced, on random histograms with empty, one-bin, saturated and block-edge rows."""
import numpy as np
import pytest

from appfusion.core.appearance import rho_d
from appfusion.core.appearance.rho_d import LOG2_HI, LOG2_LO, N_BINS, RhoDHistogram


def reference_percentile(counts: np.ndarray, q: float) -> tuple[np.ndarray, np.ndarray]:
    """The former implementation: the whole cumulative histogram in float32."""
    c = counts.astype(np.float32)
    tot = c.sum(-1, keepdims=True)
    cum = np.cumsum(c, -1)
    target = q * tot
    k = np.minimum((cum < target).sum(-1), N_BINS - 1)
    below = np.take_along_axis(cum, k[..., None], -1)[..., 0] - np.take_along_axis(c, k[..., None], -1)[..., 0]
    inbin = np.take_along_axis(c, k[..., None], -1)[..., 0]
    frac = np.clip((target[..., 0] - below) / np.maximum(inbin, 1.0), 0.0, 1.0)
    rho = np.exp2(LOG2_LO + (k + frac) * (LOG2_HI - LOG2_LO) / N_BINS)
    seen = tot[:, :, 0].min(-1) > 0
    return np.where(seen[:, None], rho, 0.0).astype(np.float32), seen


def random_histogram(rng, n: int) -> RhoDHistogram:
    h = RhoDHistogram.empty(n)
    rho = rng.uniform(0.02, 1.5, (n, 3))
    for _ in range(40):
        idx = np.flatnonzero(rng.random(n) < 0.4)
        h.add(idx, rho[idx] * rng.lognormal(0.0, 0.3, (len(idx), 3)))
    c = h.counts
    c[: n // 20] = 0                                           # never seen
    c[n // 20: n // 10, 1] = 0                                 # one channel unseen: the point is unseen
    c[n // 10: n // 8] = 0
    c[n // 10: n // 8, :, 37] = rng.integers(1, 9, (n // 8 - n // 10, 3))          # a single bin
    c[n // 8: n // 6] = 0
    c[n // 8: n // 6, :, 15:17] = 3                            # straddling a block edge
    c[n // 6: n // 5] = np.iinfo(np.uint16).max                # saturated everywhere (total 2^23)
    big = np.arange(n // 5, n // 4)                            # one big bin per row and channel
    c[big[:, None], np.arange(3), rng.integers(0, N_BINS, (len(big), 3))] = rng.integers(1, 65535, (len(big), 3))
    c[n // 4: n // 4 + 50, :, -1] = 7                          # only the last bin
    return h


@pytest.mark.parametrize("q", [0.1, 0.5, 0.01, 0.3333, 0.99])
def test_percentile_equals_the_cumulative_sum_reading(q):
    rng = np.random.default_rng(int(q * 1e4))
    n = 2 * rho_d._CHUNK_ROWS // 3 + 123                      # rows (n * 3) span chunks, the last one partial
    h = random_histogram(rng, n)
    rho, seen = h.percentile(q)
    ref_rho, ref_seen = reference_percentile(h.counts, q)
    assert rho.dtype == np.float32 and rho.shape == (n, 3)
    np.testing.assert_array_equal(seen, ref_seen)
    np.testing.assert_allclose(rho, ref_rho, rtol=1e-6, atol=0.0)
    assert seen[: n // 10].sum() == 0 and np.all(rho[: n // 10] == 0) and seen[n // 10:].all()


def test_percentile_of_one_bin_reads_inside_it():
    h = RhoDHistogram.empty(2)
    h.counts[0, :, 64] = 10                                    # the 10th percentile: 1/10 into bin 64
    rho, seen = h.percentile(0.1)
    width = (LOG2_HI - LOG2_LO) / N_BINS
    np.testing.assert_allclose(rho[0], np.exp2(LOG2_LO + (64 + 0.1) * width), rtol=1e-6)
    assert seen.tolist() == [True, False] and np.all(rho[1] == 0)


def test_percentile_outside_0_1_is_refused():
    with pytest.raises(ValueError, match="q=1.5"):
        RhoDHistogram.empty(1).percentile(1.5)
