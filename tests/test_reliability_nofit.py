"""Clusters without a Ward fit: no NaN anywhere, and every output says "no fit" and why.

The reflectance stage once returned alpha_sigma = NaN for a cluster with no usable IR entry
(the Gauss-Newton matrix of an empty buffer is singular), and the finalize stage stored NaN
as the fit residual of "no reflectance result"; a randomised session found the first
(spot, no environment phase, 1 cluster, seed 1878957654).
"""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from appfusion.core.bake.stage import DEFAULT_ALPHA, NO_FIT, run_finalize
from appfusion.core.brdf import brdf_cut, hbsab
from appfusion.core.brdf.fit import FitConfig
from appfusion.core.brdf.refine import reassign
from appfusion.core.brdf.stage import ALPHA_SIGMA_UNDETERMINED, ReflectanceResult, run_reflectance
from appfusion.core.session import Settings, StageContext
from test_brdf_stage import OPTS, SphereSource, _geometry, _run
from test_bake_core import sphere_points
from test_reliability_numeric import non_finite


def test_reflectance_with_no_usable_sample_reports_an_undetermined_sigma():
    src = SphereSource(n_pairs=3)
    geo = _geometry(src, 1000)
    geo.points_board = geo.points_board + np.float32([0.0, 0.0, 5.0])  # out of every frame's view
    ctx = StageContext("reflectance", src, Settings(n_points=1000, n_clusters=1, options=OPTS), {"geometry": geo})
    res, prog = _run(run_reflectance(ctx))
    assert isinstance(res, ReflectanceResult) and res.n_frames == 3
    assert non_finite(res) == []
    assert not res.fit_ok[0] and res.n_samples[0] == 0
    assert res.alpha_sigma[0] == np.float32(ALPHA_SIGMA_UNDETERMINED)
    says = [w for w in ctx.warnings if w.startswith("cluster 0:")]
    assert says and "too few IR samples" in says[0] and "more angles" in says[0], ctx.warnings
    assert says[0] in res.messages and says[0] in prog[-1].warnings


def test_refitting_an_emptied_cluster_stays_finite():
    p, n = sphere_points(800, seed=3)
    tree = brdf_cut.build_tree(p, n, brdf_cut.CutConfig(min_leaf=16))
    res8 = 8
    sums = np.asarray(hbsab.empty(tree.n_leaves, res8))
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    cl = brdf_cut.refresh(tree, sums, 1, brdf_cut.CutConfig(min_leaf=16), fc)
    res = ReflectanceResult.from_clusters(cl, tree, sums, brdf_cut.CutConfig(min_leaf=16), fc)
    out = reassign(res, np.arange(len(p)), 1)  # every point into a new cluster: cluster 0 is emptied
    assert len(out.alpha) == 2 and non_finite(out) == []
    np.testing.assert_array_equal(out.alpha_sigma, np.float32(ALPHA_SIGMA_UNDETERMINED))
    assert not out.fit_ok.any() and all("more angles" in m for m in out.messages) and len(out.messages) == 2


def _finalize_ctx(tmp_path, reflectance):
    p, nrm = sphere_points(2000, seed=2)
    results = {"geometry": SimpleNamespace(points_board=p, normals_board=nrm)}
    if reflectance is not None:
        results["reflectance"] = reflectance(p)
    settings = Settings(texture_size=128, options={"finalize": {"output_dir": str(tmp_path / "asset")}})
    return StageContext("finalize", None, settings, results, tmp_path)


def _finish(ctx):
    res, _ = _run(run_finalize(ctx))
    return res, json.loads((ctx.workdir / "asset" / "clusters.json").read_text())["clusters"]


def test_finalize_without_reflectance_says_no_fit(tmp_path):
    ctx = _finalize_ctx(tmp_path, None)
    res, clusters = _finish(ctx)
    assert non_finite(res) == []
    assert res.fit_residual.tolist() == [NO_FIT] and res.alpha_fitted.tolist() == [False]
    assert clusters[0]["alpha_fitted"] is False and clusters[0]["fit_residual"] is None
    assert clusters[0]["no_fit_reason"] == "no reflectance result" and clusters[0]["ward_alpha"] == pytest.approx(DEFAULT_ALPHA)


def test_finalize_replaces_an_unfitted_alpha_and_names_the_cluster(tmp_path):
    why = "cluster 1: too few IR samples to fit alpha (3 usable entries): scan it from more angles"
    ctx = _finalize_ctx(tmp_path, lambda p: SimpleNamespace(
        labels=(p[:, 2] > 0).astype(np.int32), alpha=np.float32([0.12, 0.01]), fit_rms=np.float32([0.02, 0.0]),
        fit_ok=np.array([True, False]), n_samples=np.array([400, 3]), messages=[why]))
    res, clusters = _finish(ctx)
    assert non_finite(res) == []
    np.testing.assert_allclose(res.ward_alpha, [0.12, DEFAULT_ALPHA])  # 0.01 was the fit's start, not a fit
    np.testing.assert_allclose(res.fit_residual, [0.02, NO_FIT])
    assert res.alpha_fitted.tolist() == [True, False]
    assert clusters[0]["alpha_fitted"] and clusters[0]["fit_residual"] == np.float32(0.02).item()
    assert "no_fit_reason" not in clusters[0]
    assert clusters[1]["fit_residual"] is None and clusters[1]["no_fit_reason"] == why.partition(": ")[2]
    assert [w for w in ctx.warnings if "cluster 1: no Ward fit" in w and "3 usable entries" in w]
    assert not [w for w in ctx.warnings if "cluster 0" in w]
