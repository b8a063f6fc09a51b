"""Area sampling, bilateral normals, spatial grid; least-squares sphere fit."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.geometry.points import (SpatialGrid, bilateral_normals, sample_points, sample_surface,
                                            vertex_normals)
from appfusion.core.geometry.sphere_fit import SphereFitError, fit_sphere
from test_geometry_scene import sphere_vertices_faces


def test_samples_are_area_uniform():
    # Two triangles, the second (area 3) six times the area of the first (0.5).
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 2, 0]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    P, face, bary = sample_surface(V, F, 40000, np.random.default_rng(0))
    assert abs((face == 1).mean() - 6 / 7) < 0.01
    np.testing.assert_allclose(bary.sum(1), 1)
    # Uniform inside the first triangle: the centroid of the samples is the triangle's.
    np.testing.assert_allclose(P[face == 0].mean(0), [1 / 3, 1 / 3, 0], atol=0.01)


def test_sphere_points_and_normals():
    V, F = sphere_vertices_faces([0, 0, 0.1], 0.05, 40)
    P, N = sample_points(V, F, 5000, seed=1)
    assert P.shape == (5000, 3) and P.dtype == np.float32
    r = np.linalg.norm(P - [0, 0, 0.1], axis=1)
    assert abs(r.mean() - 0.05) < 5e-4
    true_n = (P - [0, 0, 0.1]) / r[:, None]
    assert np.degrees(np.arccos(np.clip((N * true_n).sum(1), -1, 1))).max() < 5


def test_sample_normals_smooth_a_noisy_fused_surface():
    # A TSDF-like sphere: vertices 0.3 mm off the surface at random, about 2.5 mm apart.
    V, F = sphere_vertices_faces([0, 0, 0.1], 0.05, 64)
    rng = np.random.default_rng(4)
    u = (V - [0, 0, 0.1]) / 0.05
    Vn = V + u * rng.normal(0, 0.0003, (len(V), 1))
    P, N = sample_points(Vn, F, 20000, seed=2)
    _, face, bary = sample_surface(Vn, F, 20000, np.random.default_rng(2))
    raw = (bary[:, :, None] * vertex_normals(Vn, F)[F[face]]).sum(1)
    raw /= np.linalg.norm(raw, axis=1, keepdims=True)
    true_n = (P - [0, 0, 0.1]) / np.linalg.norm(P - [0, 0, 0.1], axis=1, keepdims=True)
    rms = lambda n: np.sqrt((np.degrees(np.arccos(np.clip((n * true_n).sum(1), -1, 1))) ** 2).mean())  # noqa: E731
    assert rms(N) < 0.5 * rms(raw), (rms(N), rms(raw))


def test_bilateral_smooths_noise_but_keeps_a_crease():
    rng = np.random.default_rng(0)
    g = np.linspace(-0.02, 0.02, 41)
    X, Y = np.meshgrid(g, g)
    P = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    crease = P[:, 0] > 0
    n_true = np.where(crease[:, None], [0, 0, 1.0], [np.sin(1.0), 0, np.cos(1.0)])  # 57 deg fold
    noisy = n_true + rng.normal(0, 0.08, P.shape)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    out = bilateral_normals(P, noisy, 0.003)
    err = lambda n: np.degrees(np.arccos(np.clip((n * n_true).sum(1), -1, 1)))  # noqa: E731
    assert np.median(err(out)) < 0.5 * np.median(err(noisy))
    # Right at the fold the two sides stay apart: no normal ends up half-way.
    near = np.abs(P[:, 0]) < 0.0015
    assert np.percentile(err(out)[near], 90) < 15


def test_grid_nearest_matches_brute_force():
    rng = np.random.default_rng(2)
    P = rng.uniform(-0.1, 0.1, (5000, 3))
    grid = SpatialGrid.build(P, 0.02)
    q = rng.uniform(-0.1, 0.1, (500, 3))
    idx, dist = grid.nearest(q)
    d_all = np.linalg.norm(q[:, None] - P[None], axis=2)
    true_i, true_d = d_all.argmin(1), d_all.min(1)
    found = true_d <= 0.01
    assert (idx[found] == true_i[found]).all()
    assert (idx[~found] == -1).all()
    np.testing.assert_allclose(dist[found], true_d[found])


def test_vertex_normals_of_a_flat_patch():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    np.testing.assert_allclose(vertex_normals(V, np.array([[0, 1, 2]])), [[0, 0, 1]] * 3)


def test_sphere_fit_known_answer_with_noise_and_outliers():
    rng = np.random.default_rng(3)
    c, r = np.array([0.01, -0.02, 0.05]), 0.05
    d = rng.normal(size=(3000, 3))
    d = d[d[:, 2] > -0.3]                      # a cap, as a scan sees it
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = c + d * (r + rng.normal(0, 0.001, (len(d), 1)))
    P[:50] += rng.normal(0, 0.02, (50, 3))    # stray points off the ball
    fit = fit_sphere(P, max_rms_m=0.002)
    assert abs(fit.radius_m - r) < 0.01 * r
    assert np.linalg.norm(fit.center - c) < 0.001
    assert fit.rms_m < 0.0015


def test_a_cube_is_not_a_ball():
    rng = np.random.default_rng(4)
    P = rng.uniform(-0.05, 0.05, (2000, 3))
    P[np.arange(2000), rng.integers(0, 3, 2000)] = rng.choice([-0.05, 0.05], 2000)
    with pytest.raises(SphereFitError, match="not spherical enough: fit residual"):
        fit_sphere(P, max_rms_m=0.002)
    with pytest.raises(SphereFitError, match="at least 10 points"):
        fit_sphere(np.zeros((3, 3)))
