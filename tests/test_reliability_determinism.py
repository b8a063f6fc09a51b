"""Run-to-run reproducibility of the geometry stage's output.

open3d's marching cubes returns the same surface in a different vertex and face order on
every run (its voxel hash map), and the points are sampled by face index: two identical
runs sampled different points, so a killed-and-resumed session (geometry rerun in a new
process) clustered and fitted different points (alpha off by ~20 % on a short session).
``canonical_mesh`` puts the mesh in one order; the kill test
(tests/test_reliability_kill.py) then checks the resumed session equals an uninterrupted one.
"""
from __future__ import annotations

import numpy as np

from appfusion.core.geometry.points import sample_points
from appfusion.core.geometry.stage import canonical_mesh
from test_bake_core import sphere_points


def _shuffled(V, F, seed):
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(V))
    inv = np.argsort(perm)
    F2 = inv[F][rng.permutation(len(F))]
    return V[perm], np.roll(F2, int(rng.integers(0, 3)), axis=1).astype(F.dtype)   # rotations keep the winding


def _mesh():
    from appfusion.core.bake.mesh import ball_pivot

    p, n = sphere_points(1500, seed=4)
    m = ball_pivot(p, n)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)


def test_canonical_mesh_is_the_same_whatever_the_order():
    V, F = _mesh()
    a = canonical_mesh(V, F)
    for seed in (1, 2):
        b = canonical_mesh(*_shuffled(V, F, seed))
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    # The same triangles with the same winding: each face's corner positions, up to rotation.
    def corners(V, F):   # each face from its lowest corner (by position), winding kept
        out = set()
        for c in V[F]:
            s = min(range(3), key=lambda k: tuple(c[k]))
            out.add(tuple(np.roll(c, -s, 0).ravel()))
        return out
    assert corners(V, F) == corners(*a)
    assert canonical_mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))[0].shape == (0, 3)


def test_points_sampled_from_a_reordered_mesh_are_identical():
    V, F = _mesh()
    p1, n1 = sample_points(*canonical_mesh(V, F), 500, seed=3)
    p2, n2 = sample_points(*canonical_mesh(*_shuffled(V, F, 7)), 500, seed=3)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(n1, n2)
    # Without the canonical order they differ (what made resumed sessions differ).
    p3, _ = sample_points(*_shuffled(V, F, 7), 500, seed=3)
    assert not np.array_equal(p1, p3)
