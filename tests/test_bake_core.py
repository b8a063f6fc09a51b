"""Known-answer tests for core/bake: ball pivoting, UVs, rasterising, baking, export, stage."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from appfusion.core.bake.bake import (bake_vertex_labels, bake_vertex_values, dilate_sources,
                                      fill_unseen, rasterize)
from appfusion.core.bake.export import MAP_FILES, read_obj, write_maps, write_obj
from appfusion.core.bake.mesh import ball_pivot, boundary_edge_count, orient_faces
from appfusion.core.bake.stage import run_finalize
from appfusion.core.brdf import hbsab
from appfusion.core.bake.uv import unwrap
from appfusion.core.exr import read_exr
from appfusion.core.session import Settings, StageContext


def sphere_points(n: int, radius: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random points on a sphere at the origin and their outward normals."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (radius * d).astype(np.float32), d.astype(np.float32)


@pytest.fixture(scope="module")
def sphere_mesh():
    p, nrm = sphere_points(3000)
    return p, nrm, ball_pivot(p, nrm)


def test_ball_pivot_sphere_is_watertight_genus_zero(sphere_mesh):
    p, _, m = sphere_mesh
    assert boundary_edge_count(m.faces) == 0
    edges = np.unique(np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]]), 1), axis=0)
    assert len(m.vertices) - len(edges) + len(m.faces) == 2  # Euler characteristic of a sphere
    # Vertices are the sample points themselves, and point_index says which.
    np.testing.assert_array_equal(m.vertices, p[m.point_index])
    assert len(m.vertices) >= 0.99 * len(p)
    # Faces wind outward: the face normal agrees with the position (centre at the origin).
    tri = m.vertices[m.faces].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", fn, tri.mean(1)) > 0)


def test_orient_faces_turns_exactly_the_faces_wound_against_the_normals(sphere_mesh):
    p, nrm, m = sphere_mesh
    faces = m.faces.astype(np.int64)
    pts, n = p[m.point_index], nrm[m.point_index]
    turned = np.random.default_rng(2).random(len(faces)) < 0.1
    bad = faces.copy()
    bad[turned] = bad[turned][:, [1, 0, 2]]
    fixed, n_flipped = orient_faces(pts, n, bad)
    assert n_flipped == turned.sum()
    # Same triangles, each wound like the original (a cyclic shift of it).
    np.testing.assert_array_equal(np.sort(fixed, 1), np.sort(faces, 1))
    for a, b in zip(fixed[turned][:50], faces[turned][:50]):
        assert any(np.array_equal(np.roll(a, k), b) for k in range(3))
    assert orient_faces(pts, n, faces)[1] == 0


def test_ball_pivot_rejects_bad_input():
    p, n = sphere_points(100)
    with pytest.raises(ValueError, match="normals"):
        ball_pivot(p, n[:50])
    p[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ball_pivot(p, n)


def test_rasterize_one_triangle_known_texels():
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    tm = rasterize(uv, np.array([[0, 1, 2]]), 4, dilate_px=0)
    # Texel (row r, col c) has centre u = (c + .5)/4, v = 1 - (r + .5)/4: inside iff c <= r.
    r, c = np.mgrid[0:4, 0:4]
    np.testing.assert_array_equal(tm.covered, c <= r)
    # Barycentrics reproduce the texel centre.
    b = tm.bary[tm.covered]
    uc = (c[tm.covered] + 0.5) / 4
    vc = 1 - (r[tm.covered] + 0.5) / 4
    np.testing.assert_allclose(b @ uv, np.stack([uc, vc], 1), atol=1e-6)


def test_bake_reproduces_constant_and_linear_fields(sphere_mesh):
    _, _, m = sphere_mesh
    atlas = unwrap(m.vertices, m.faces, 256)
    assert atlas.uv.min() >= 0 and atlas.uv.max() <= 1 and len(atlas.faces) == len(m.faces)
    assert set(np.unique(atlas.vertex_source)) == set(range(len(m.vertices)))
    tm = rasterize(atlas.uv, atlas.faces, 256)
    assert tm.covered.mean() > 0.2
    reach = tm.source >= 0
    const = bake_vertex_values(tm, atlas.faces, np.tile([0.25, 0.5, 0.75], (len(atlas.uv), 1)))
    np.testing.assert_allclose(const[reach], np.tile([0.25, 0.5, 0.75], (reach.sum(), 1)), atol=1e-6)
    assert (const[~reach] == 0).all()
    # A field linear in position is interpolated exactly: texel value == value at the texel's 3D point.
    pos = m.vertices[atlas.vertex_source].astype(np.float64)
    z = bake_vertex_values(tm, atlas.faces, pos[:, 2])
    p3 = np.einsum("nk,nkc->nc", tm.bary[tm.covered], pos[atlas.faces[tm.face[tm.covered]]])
    np.testing.assert_allclose(z[tm.covered], p3[:, 2], atol=1e-6)


def test_unwrap_charts_every_face_of_a_finely_sampled_scan():
    # 20k points on a 3 cm sphere give faces of 0.2 mm^2 (median), 30 % of them in metres under
    # xatlas's degenerate-area threshold (1.2e-7): unscaled, those got no chart and uv (0, 0).
    p, nrm = sphere_points(20_000, radius=0.03)
    m = ball_pivot(p, nrm)
    tri = m.vertices[m.faces].astype(np.float64)
    area3 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert (area3 < 1.2e-7).mean() > 0.2
    atlas = unwrap(m.vertices, m.faces, 512)
    # The mesh goes to xatlas in about 20 pieces; the atlas's faces come back in input order.
    assert np.array_equal(atlas.vertex_source[atlas.faces], m.faces)
    e = atlas.uv[atlas.faces].astype(np.float64) * 512
    area2 = 0.5 * np.abs((e[:, 1, 0] - e[:, 0, 0]) * (e[:, 2, 1] - e[:, 0, 1])
                         - (e[:, 2, 0] - e[:, 0, 0]) * (e[:, 1, 1] - e[:, 0, 1]))
    assert np.all(area2 > 1e-4)
    # Texels per unit area about equal over the faces: no face shrunk to a point.
    ratio = area2 / area3
    assert np.percentile(ratio, 1) > 0.2 * np.median(ratio)


def test_dilation_fills_seams_from_the_nearest_chart_texel():
    valid = np.zeros((6, 6), bool)
    valid[2, 2] = True
    src = dilate_sources(valid, 2)
    assert (src[0:5, 0:5] == 2 * 6 + 2).all()  # within 2 steps (8-neighbour)
    assert (src[5, :] == -1).all() and (src[:, 5] == -1).all()
    # Two charts side by side: a gutter texel copies the nearer chart, never a blend.
    valid = np.zeros((1, 7), bool)
    valid[0, 0] = valid[0, 6] = True
    src = dilate_sources(valid, 3)
    np.testing.assert_array_equal(src[0], [0, 0, 0, 0, 6, 6, 6])


def test_cluster_labels_are_not_blended():
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    tm = rasterize(uv, np.array([[0, 1, 2]]), 8, dilate_px=8)
    lab = bake_vertex_labels(tm, np.array([[0, 1, 2]]), np.array([3, 5, 7]))
    assert set(np.unique(lab)) == {3, 5, 7}


def test_fill_unseen_grows_from_seen_neighbours():
    # A strip of triangles: vertices 0..5 along a line pairwise joined.
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    vals = np.array([1.0, 3.0, 0.0, 0.0, 0.0, 0.0])
    seen = np.array([True, True, False, False, False, False])
    out = fill_unseen(vals, seen, faces)
    assert out[2] == pytest.approx(2.0) and out[3] == pytest.approx(3.0)  # ring 1: means of seen neighbours
    assert out[4] == pytest.approx(2.5) and out[5] == pytest.approx(3.0)  # ring 2: from ring 1
    np.testing.assert_array_equal(fill_unseen(vals, np.zeros(6, bool), faces), 0.0)


def test_exr_and_obj_round_trip(tmp_path, sphere_mesh):
    rng = np.random.default_rng(1)
    maps = {"albedo": rng.random((16, 16, 3)).astype(np.float32), "roughness": rng.random((16, 16)).astype(np.float32)}
    paths = write_maps(tmp_path, maps)
    for name, img in maps.items():
        np.testing.assert_array_equal(read_exr(paths[name]), img)
    _, _, m = sphere_mesh
    uv = rng.random((len(m.vertices), 2)).astype(np.float32)
    write_obj(tmp_path / "mesh.obj", m.vertices, m.faces, uv)
    v, f, t, n = read_obj(tmp_path / "mesh.obj")
    np.testing.assert_allclose(v, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(f, m.faces)
    np.testing.assert_allclose(t, uv, atol=1e-6)
    assert n is None
    nrm = sphere_mesh[1][m.point_index]
    write_obj(tmp_path / "mesh.obj", m.vertices, m.faces, uv, nrm)
    np.testing.assert_allclose(read_obj(tmp_path / "mesh.obj")[3], nrm, atol=1e-5)
    text = (tmp_path / "mesh.obj").read_text().replace("f 1/1/1 ", "f 1/1/2 ", 1)
    (tmp_path / "bad.obj").write_text(text)
    with pytest.raises(ValueError, match="bad.obj:.*one UV"):
        read_obj(tmp_path / "bad.obj")
    with pytest.raises(ValueError, match="unknown map"):
        write_maps(tmp_path, {"nope": maps["roughness"]})


def _leaf_buffers(seen_highlight: list[bool], res: int = 8) -> np.ndarray:
    """HBSABs (L, res^2, NCH), one weighty entry each: the one nearest the normal where the
    leaf saw its highlight, else the most grazing one."""
    deg = np.degrees(np.arccos(np.asarray(hbsab.square_to_hemi(hbsab.entry_centres(res)))[:, 2]))
    sums = hbsab.empty(len(seen_highlight), res)
    for leaf, seen in enumerate(seen_highlight):
        sums[leaf, np.argmin(deg) if seen else np.argmax(deg), hbsab.W] = 10.0
    return sums


def _ctx(tmp_path, n=3000, with_albedo=True):
    p, nrm = sphere_points(n, seed=2)
    labels = (p[:, 2] > 0).astype(np.int32)
    rho_d = np.stack([0.5 + 5 * p[:, 2], np.full(n, 0.3), np.full(n, 0.2)], 1).astype(np.float32)
    seen = np.where(p[:, 2] < -0.04, 0, 3).astype(np.int32)  # the bottom cap was never seen
    results = {
        "geometry": SimpleNamespace(points_board=p, normals_board=nrm),
        # Two leaves, the lower and upper half; only the upper one saw its highlight.
        "reflectance": SimpleNamespace(labels=labels, alpha=np.array([0.1, 0.3], np.float32),
                                       fit_rms=np.array([0.01, 0.02]), alpha_sigma=np.array([0.004, 0.02]),
                                       leaf_of_point=(p[:, 2] > 0.02).astype(np.int32), w_min=2.0,
                                       leaf_sums=_leaf_buffers(seen_highlight=[False, True])),
    }
    if with_albedo:
        results["albedo"] = SimpleNamespace(rho_d=np.where(seen[:, None] > 0, rho_d, 0), seen_count=seen,
                                            rho_s=np.array([[0.04, 0.04, 0.04], [0.1, 0.05, 0.0]], np.float32),
                                            rho_s_sigma=np.full((2, 3), 0.003, np.float32))
    settings = Settings(texture_size=256, options={"finalize": {"output_dir": str(tmp_path / "asset")}})
    return StageContext("finalize", None, settings, results, tmp_path), p, rho_d


def _run(ctx):
    gen = run_finalize(ctx)
    progress = []
    while True:
        try:
            progress.append(next(gen))
        except StopIteration as stop:
            return stop.value, progress


def test_finalize_stage_writes_the_asset(tmp_path):
    ctx, p, rho_d = _ctx(tmp_path)
    res, progress = _run(ctx)
    assert progress[-1].fraction == 1.0 and len(progress) >= 5
    out = tmp_path / "asset"
    for name in MAP_FILES:
        assert (out / MAP_FILES[name]).is_file(), name
    v, f, uv, nrm = read_obj(out / "mesh.obj")
    np.testing.assert_array_equal(f, res.faces)
    # Every face is wound with its corners' normals (Cycles shades a back-wound face dark).
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, nrm[f].sum(1)) > 0)
    clusters = json.loads((out / "clusters.json").read_text())["clusters"]
    assert [c["point_count"] for c in clusters] == np.bincount((p[:, 2] > 0).astype(int)).tolist()
    assert clusters[1]["ward_alpha"] == pytest.approx(0.3) and clusters[1]["rho_s"][1] == pytest.approx(0.05)
    assert clusters[1]["principled"]["specular_tint"] == pytest.approx([1.0, 0.5, 0.0])
    assert clusters[0]["fit_residual"] == pytest.approx(0.01)
    assert clusters[1]["ward_alpha_sigma"] == pytest.approx(0.02)
    # The upper cluster's points above z 0.02 saw their highlight, the lower cluster's none.
    share = np.mean(p[p[:, 2] > 0, 2] > 0.02)
    assert clusters[0]["highlight_seen_share"] == 0.0 and clusters[1]["highlight_seen_share"] == pytest.approx(share)
    assert clusters[0]["rho_s_sigma"] == pytest.approx([0.003] * 3)
    # Albedo where seen matches the field at the texel's 3D point; unseen is filled and marked.
    tm = rasterize(uv, f, 256)
    pos = np.einsum("nk,nkc->nc", tm.bary[tm.covered], v[f[tm.face[tm.covered]]])
    albedo = read_exr(out / "albedo.exr")[tm.covered]
    coverage = read_exr(out / "coverage.exr")[tm.covered]
    well_seen = coverage > 0.999
    assert well_seen.mean() > 0.8
    np.testing.assert_allclose(albedo[well_seen, 0], 0.5 + 5 * pos[well_seen, 2], atol=2e-3)
    bottom = pos[:, 2] < -0.046
    assert (coverage[bottom] == 0).all()
    assert np.all(np.abs(albedo[bottom, 0] - (0.5 + 5 * -0.04)) < 0.05)  # filled from the seen rim
    hl = read_exr(out / "highlight.exr")[tm.covered]
    assert (hl[pos[:, 2] > 0.03] > 0.999).all() and (hl[pos[:, 2] < 0.01] < 0.001).all()
    clusters_map = read_exr(out / "clusters.exr")[tm.covered]
    agree = clusters_map == (pos[:, 2] > 0)
    assert agree.mean() > 0.97
    rough = read_exr(out / "roughness.exr")[tm.covered]
    np.testing.assert_allclose(np.unique(np.round(rough[np.abs(pos[:, 2]) > 0.01], 4)),
                               np.round(res.roughness, 4), atol=1e-4)


def test_finalize_without_albedo_is_roughness_only(tmp_path):
    ctx, _, _ = _ctx(tmp_path, with_albedo=False)
    (tmp_path / "asset").mkdir()
    (tmp_path / "asset" / "albedo.exr").write_bytes(b"old")
    res, progress = _run(ctx)
    out = tmp_path / "asset"
    assert any("roughness only" in w for w in ctx.warnings)
    assert (out / "roughness.exr").is_file() and not (out / "albedo.exr").exists()
    assert not res.has_albedo
    clusters = json.loads((out / "clusters.json").read_text())["clusters"]
    assert all(c["rho_s_sigma"] is None and not c["rho_s_measured"] for c in clusters)
