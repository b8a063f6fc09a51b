import numpy as np
import pytest

from appfusion.core.brdf.nearest import nearest, squared_distances


def test_squared_distances_are_the_plain_ones():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(squared_distances(a, b), ((a[:, None] - b[None]) ** 2).sum(-1), rtol=1e-12)


@pytest.mark.parametrize("block", [1, 3, 4096])
def test_nearest_finds_the_k_closest_in_any_block_size(block):
    b = np.stack([np.array([0.0, 1.0, 3.0, 4.0, 6.0]), np.zeros(5), np.zeros(5)], 1)
    a = np.array([[0.9, 0, 0], [5.8, 0, 0]])
    near, d2 = nearest(a, b, 2, block=block)
    assert [set(r) for r in near] == [{0, 1}, {3, 4}]
    np.testing.assert_allclose(np.sort(d2, 1), [[0.01, 0.81], [0.04, 3.24]], atol=1e-12)
    # Among themselves, no point is its own neighbour.
    self_near, _ = nearest(b, b, 1, block=block, skip_self=True)
    np.testing.assert_array_equal(self_near[:, 0], [1, 0, 3, 2, 3])
