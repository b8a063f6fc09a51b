import dataclasses
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from appfusion.core.brdf import brdf_cut, hbsab, kmeans, synth
from appfusion.core.brdf.fit import FitConfig
from appfusion.core.brdf.fusion import fuse_frame
from appfusion.core.brdf.refine import reassign
from appfusion.core.brdf.stage import ReflectanceResult

RES = 32


def _sphere(n, seed=0):
    return synth.sphere_cap(n, seed=seed)


def test_tree_structure():
    P, N = _sphere(3000)
    t = brdf_cut.build_tree(P, N, brdf_cut.CutConfig(min_leaf=20))
    sizes = np.diff(t.leaf_start)
    assert sizes.min() >= 20 and sizes.max() < 40 and sizes.sum() == 3000
    assert np.array_equal(np.sort(t.perm), np.arange(3000))
    np.testing.assert_array_equal(t.leaf_of_point[t.perm], np.repeat(np.arange(t.n_leaves), sizes))
    inner = np.flatnonzero(t.left >= 0)
    assert np.all(t.leaf_lo[inner] == t.leaf_lo[t.left[inner]])
    assert np.all(t.leaf_hi[t.left[inner]] == t.leaf_lo[t.right[inner]])
    assert np.all(t.leaf_hi[inner] == t.leaf_hi[t.right[inner]])
    assert t.leaf_lo[0] == 0 and t.leaf_hi[0] == t.n_leaves
    # Leaves are compact in position: far smaller than the object.
    spread = [np.ptp(P[t.perm[t.leaf_start[i]:t.leaf_start[i + 1]]], 0).max() for i in range(t.n_leaves)]
    assert np.median(spread) < 0.03
    with pytest.raises(ValueError, match="finite"):
        brdf_cut.build_tree(np.full((10, 3), np.nan), N[:10])


def test_node_weights_and_cut_refinement():
    P, N = _sphere(1000)
    t = brdf_cut.build_tree(P, N, brdf_cut.CutConfig(min_leaf=30))
    leaf_w = np.random.default_rng(0).uniform(0, 1, (t.n_leaves, 16)).astype(np.float32)
    nw = brdf_cut.node_weights(t, leaf_w)
    np.testing.assert_allclose(nw[0], leaf_w.sum(0), rtol=1e-5)
    none = brdf_cut.cut_nodes(t, np.zeros(t.n_nodes, bool))
    assert list(none) == [0]
    every = brdf_cut.cut_nodes(t, np.ones(t.n_nodes, bool))
    assert np.array_equal(np.sort(every), np.sort(t.node_of_leaf))
    # Only the root's left child reliable: the cut is the root's two children.
    rel = np.zeros(t.n_nodes, bool)
    rel[t.left[0]] = True
    assert list(brdf_cut.cut_nodes(t, rel)) == [t.left[0], t.right[0]]
    # Any cut partitions the leaves.
    rel = np.random.default_rng(1).random(t.n_nodes) < 0.5
    cut = brdf_cut.cut_nodes(t, rel)
    spans = np.concatenate([np.arange(t.leaf_lo[c], t.leaf_hi[c]) for c in cut])
    assert np.array_equal(spans, np.arange(t.n_leaves))


def test_kmeans_masked_distance_and_blobs():
    x = jnp.asarray([[1.0, 2.0, 0.0]])
    wx = jnp.asarray([[1.0, 3.0, 0.0]])
    c = jnp.asarray([[0.0, 0.0, 5.0]])
    m = jnp.asarray([[1.0, 1.0, 1.0]])
    # (1 * 1 + 3 * 4) / 4; the third entry is unobserved in x.
    assert np.isclose(float(kmeans.distances(x, wx, c, m)[0, 0]), 13.0 / 4.0)
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0], [5, 0], [0, 5]], np.float32)
    truth = rng.integers(0, 3, 300)
    pts = (centres[truth] + rng.normal(0, 0.3, (300, 2))).astype(np.float32)
    valid = np.ones(300, bool)
    valid[-20:] = False
    lab, cc, mm = kmeans.kmeans(jnp.asarray(pts), jnp.ones_like(jnp.asarray(pts)), jnp.asarray(valid),
                                jax.random.PRNGKey(0), k=3)
    lab = np.asarray(lab)
    # One-to-one with the truth on the valid points.
    conf = np.zeros((3, 3), int)
    np.add.at(conf, (lab[valid], truth[valid]), 1)
    assert conf.max(1).sum() == valid.sum() and len(set(conf.argmax(1))) == 3


@lru_cache(maxsize=None)
def _scanned(n_frames=60, n_points=4000):
    """A cap of a sphere, alpha 0.1 where x < 0 and 0.35 where x > 0, seen from an orbit;
    IR counts from the architecture's sensor model. Returns (tree, leaf_sums, truth, cfg)."""
    P, N = synth.sphere_cap(n_points)
    truth = (P[:, 0] > 0).astype(int)
    alpha = np.where(truth == 1, 0.35, 0.1).astype(np.float32)
    cfg = brdf_cut.CutConfig(min_leaf=16, min_weight=100.0)
    tree = brdf_cut.build_tree(P, N, cfg)
    F = hbsab.local_frames(N)
    sums = jnp.asarray(hbsab.empty(tree.n_leaves, RES))
    idx_p = np.zeros(len(P), np.int32)
    cnt_p = np.zeros(len(P), np.float32)
    for seen, counts, cam, em in synth.ir_frames(P, N, F, alpha, n_frames, seed=5):
        m = len(seen)
        idx_p[:m], cnt_p[:m] = seen, counts
        sums = fuse_frame(sums, jnp.asarray(P), jnp.asarray(F), jnp.asarray(tree.leaf_of_point), jnp.asarray(idx_p),
                          jnp.asarray(cnt_p), jnp.asarray(np.arange(len(P)) < m), jnp.asarray(cam), jnp.asarray(em),
                          jnp.float32(synth.BG), jnp.float32(synth.GAMMA), res=RES, min_cos=0.15, bistatic=True)
    return tree, np.asarray(sums), truth, cfg


def _accuracy(labels, truth):
    conf = np.zeros((labels.max() + 1, 2))
    np.add.at(conf, (labels, truth), 1)
    return conf.max(1).sum() / len(truth), conf.argmax(1)


def test_refresh_clusters_and_fits_synthetic_scan():
    tree, sums, truth, cfg = _scanned()
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    cl = brdf_cut.refresh(tree, sums, 2, cfg, fc)
    acc, which = _accuracy(cl.labels, truth)
    assert cl.k == 2 and acc > 0.9
    want = np.array([0.1, 0.35])[which]
    assert np.all(np.abs(cl.alpha - want) / want < 0.1), (cl.alpha, want)
    assert np.all(cl.ok) and np.all(cl.alpha_sigma > 0)
    # A warm-started refresh keeps the label colours.
    again = brdf_cut.refresh(tree, sums, 2, cfg, fc, prev=cl)
    assert (again.labels == cl.labels).mean() > 0.95
    # ... and refits its clusters from their last fits (a few steps, not the start grid),
    # landing where a cold fit of the same pools does.
    pools = brdf_cut.pool_weights(np.eye(2, dtype=np.float32)[again.leaf_label], again.leaf_pool)
    cold = brdf_cut.fit_clusters(sums, pools, fc, again.leaf_diffuse)
    np.testing.assert_allclose(again.alpha, cold["alpha"], rtol=2e-3)
    # More clusters than reliable regions: reduced, with a message (leaves outside one
    # small subtree wiped, so only a few nodes stay reliable).
    sub = tree.left[tree.left[tree.left[0]]]
    part = sums.copy()
    part[: tree.leaf_lo[sub]] = 0
    part[tree.leaf_hi[sub]:] = 0
    few = brdf_cut.refresh(tree, part, 16, cfg, fc)
    assert few.k < 16 and any("instead of 16" in m for m in few.messages)


def test_node_fits_refit_from_an_earlier_solution():
    tree, sums, truth, cfg = _scanned()
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    _, half, _, _ = _scanned(n_frames=30)
    early = brdf_cut.refresh(tree, half, 2, cfg, fc, restart=True)
    cl = brdf_cut.refresh(tree, sums, 2, cfg, fc, restart=True)
    rel = np.isfinite(cl.cut_fit[:, 0])
    nodes = cl.cut[rel]
    cut_sums = brdf_cut.range_sums(sums, tree.leaf_lo[nodes], tree.leaf_hi[nodes])
    cold = brdf_cut.node_fits(cut_sums, fc)
    # Started from the 30-frame fits (of the node itself, or of the node of the earlier cut
    # that held its first leaf), five steps land where the cold fit does.
    start = brdf_cut._previous_fits(tree, early, nodes)
    assert np.isfinite(start[:, 0]).mean() > 0.5
    warm = brdf_cut.node_fits(cut_sums, fc, start)
    both = cold["ok"] & warm["ok"]
    assert both.mean() > 0.9
    np.testing.assert_allclose(warm["alpha"][both], cold["alpha"][both], rtol=0.02)
    # Rows without a start (NaN) are fitted cold, as with no start at all.
    none = brdf_cut.node_fits(cut_sums, fc, np.full((len(nodes), 3), np.nan, np.float32))
    np.testing.assert_array_equal(none["alpha"], cold["alpha"])
    # A refresh with an earlier clustering starts from its fits, unless told to restart.
    again = brdf_cut.refresh(tree, sums, 2, cfg, fc, prev=early)
    np.testing.assert_allclose(np.sort(again.alpha), np.sort(cl.alpha), rtol=0.03)
    fresh = brdf_cut.refresh(tree, sums, 2, cfg, fc, prev=early, restart=True)
    np.testing.assert_array_equal(fresh.cut_fit, cl.cut_fit)


def test_unscanned_object_says_where_to_scan():
    P, N = _sphere(500)
    tree = brdf_cut.build_tree(P, N, brdf_cut.CutConfig(min_leaf=16))
    cl = brdf_cut.refresh(tree, hbsab.empty(tree.n_leaves, RES), 3, brdf_cut.CutConfig(min_leaf=16), FitConfig())
    assert not cl.ok.any() and any("keep scanning" in m and "around (" in m for m in cl.messages)


def test_manual_refinement_refits_without_rescanning():
    tree, sums, truth, cfg = _scanned()
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    cl = brdf_cut.refresh(tree, sums, 1, cfg, fc, restart=True)  # one cluster: a mixture of both alphas
    res = ReflectanceResult.from_clusters(cl, tree, sums, cfg, fc)
    assert 0.1 < float(cl.alpha[0]) < 0.35
    # Paint the rough half into a new cluster: both halves get their own alpha back.
    out = reassign(res, np.flatnonzero(truth == 1), 1)
    assert len(out.alpha) == 2 and np.all(out.fit_ok)
    assert abs(out.alpha[0] - 0.1) / 0.1 < 0.15 and abs(out.alpha[1] - 0.35) / 0.35 < 0.15
    assert np.array_equal(res.labels, cl.labels)  # the input is untouched
    with pytest.raises(ValueError, match="cluster=5"):
        reassign(res, [0], 5)
    assert res.alpha_fit == "shared" and len(res.cut_leaf_lo) == len(cl.cut)
    with pytest.raises(ValueError, match="point_ids"):
        reassign(res, [10**7], 0)


def test_refitting_unchanged_clusters_gives_the_stage_s_alphas():
    """The refit pools each leaf with the stage's pool weight and, for the "shared" alpha_fit,
    fits one alpha over the cluster's cut nodes, as the stage's last refresh did; pooling every
    leaf whole instead (a result saved without the cut) reads the smooth cluster 2.6 % apart."""
    tree, sums, truth, cfg = _scanned()
    fc = FitConfig(w_min=2.0, diffuse="fit", bistatic=True)
    cl = brdf_cut.refresh(tree, sums, 2, cfg, fc, restart=True)
    res = ReflectanceResult.from_clusters(cl, tree, sums, cfg, fc)
    assert 0.0 < res.leaf_pool.mean() < 1.0      # some leaves are kept out of the pool
    for c in range(2):
        out = reassign(res, np.flatnonzero(res.labels == c), c)
        np.testing.assert_allclose(out.alpha, cl.alpha, rtol=1e-5)
        np.testing.assert_allclose(out.alpha_sigma, res.alpha_sigma, rtol=1e-4)
    whole = dataclasses.replace(res, leaf_pool=np.zeros(0, np.float32), alpha_fit="pooled")
    low = np.argmin(cl.alpha)
    assert abs(reassign(whole, np.flatnonzero(res.labels == low), low).alpha[low] / cl.alpha[low] - 1) > 0.01


def _lobe_buffer(alpha, max_deg, min_deg=0.0, rho_d=0.2, rho_s=0.5, noise=0.002, seed=0, clip_deg=0.0, clip_low=0.0):
    """One HBSAB (E, NCH) holding a Ward lobe (+ diffuse level and noise) at the entries whose
    half vector lies between min_deg and max_deg off the normal. An entry's value is the lobe's
    mean over it (8 x 8 points), as samples spread over an entry average. Entries within
    clip_deg of the normal also hold clipped samples (4 % of their weight), and the average of
    the rest reads clip_low (a share) low: the brightest samples are the ones missing."""
    from appfusion.core.brdf.ward import ward_retro
    rng = np.random.default_rng(seed)
    c = hbsab.entry_centres(RES)
    fine = np.asarray(ward_retro(jnp.float32(alpha), hbsab.entry_subsamples(jnp.asarray(c), 8, RES))).mean(1)
    h = np.asarray(hbsab.square_to_hemi(jnp.asarray(c)))
    deg = np.degrees(np.arccos(np.clip(h[:, 2], -1, 1)))
    v = rho_d + rho_s * fine + rng.normal(0, noise, len(h))
    w = np.where((deg >= min_deg) & (deg <= max_deg), 10.0, 0.0)
    clipped = (deg < clip_deg) & (w > 0)
    v = np.where(clipped, v * (1.0 - clip_low), v)
    out = np.zeros((RES * RES, hbsab.NCH), np.float32)
    out[:, hbsab.W], out[:, hbsab.WV], out[:, hbsab.WQ] = w, w * v, w
    out[:, hbsab.WU], out[:, hbsab.WT] = w * c[:, 0], w * c[:, 1]
    out[:, hbsab.WS] = np.where(clipped, 0.4, 0.0)
    out[:, hbsab.WSV] = out[:, hbsab.WS] * v.max()
    return out


def test_profile_labels_tell_lobes_apart_from_their_tails():
    fc = FitConfig(w_min=2.0, bistatic=False)
    alphas = np.array([0.1, 0.35], np.float32)
    # Samples 8-35 degrees off the normal only (no peak), each lobe with its own scale.
    bufs = np.stack([_lobe_buffer(0.1, 35, 8, rho_s=0.8, seed=1), _lobe_buffer(0.35, 35, 8, rho_s=0.2, seed=2),
                     _lobe_buffer(0.1, 85, 60, seed=3)])       # the last sees no highlight at all
    lab, conf = brdf_cut.profile_labels(bufs, alphas, fc, w_entry=2.0)
    assert list(lab[:2]) == [0, 1]
    assert conf[0] > 20 and conf[1] > 20, conf
    assert conf[2] < 5, conf
    # Only buffers that came within max_deg of their highlight are confident.
    _, near = brdf_cut.profile_labels(bufs, alphas, fc, w_entry=2.0, max_deg=10.0)
    _, far = brdf_cut.profile_labels(bufs, alphas, fc, w_entry=2.0, max_deg=5.0)
    np.testing.assert_array_equal(near, conf)
    assert np.all(far == 0)
    # One lobe: every buffer is it, with certainty; an empty buffer has no confidence.
    lab1, conf1 = brdf_cut.profile_labels(np.concatenate([bufs, np.zeros_like(bufs[:1])]), alphas[:1], fc, 2.0)
    assert np.all(lab1 == 0) and np.all(np.isinf(conf1[:3])) and conf1[3] == 0


def test_profile_labels_model_an_entry_as_its_average_and_leave_out_clipped_entries():
    fc = FitConfig(w_min=2.0, bistatic=False)
    # A lobe as narrow as an entry: point-sampled at the centres, the 15 % broader one fits better.
    a = 0.05
    lab, _ = brdf_cut.profile_labels(_lobe_buffer(a, 30, noise=0.0)[None], np.array([a / 1.15, a, a * 1.15]), fc, 2.0)
    assert lab[0] == 1
    # Near-peak entries whose unclipped rest reads 25 % low: left in, alpha 0.12 reads as 0.14.
    buf = _lobe_buffer(0.12, 30, noise=0.0, clip_deg=6.0, clip_low=0.25)
    assert (buf[:, hbsab.WS] > 0).sum() >= 4
    lab, conf = brdf_cut.profile_labels(buf[None], np.array([0.12, 0.14]), fc, 2.0)
    assert lab[0] == 0 and conf[0] > 20


def test_entry_lobes_average_the_lobe_over_each_entry():
    res, n = 16, 6
    got = brdf_cut.entry_lobes(np.log([0.1, 0.4]), np.log([1.0, 2.0]), res, n)
    assert got.shape == (2, res * res)
    from appfusion.core.brdf.ward import ward_retro
    uv = hbsab.entry_centres(res)
    off = ((np.arange(n) + 0.5) / n - 0.5) / res
    j = int(np.argmin(((uv - 0.5) ** 2).sum(1)))      # the entry next to the normal
    pts = np.clip(uv[j] + np.stack(np.meshgrid(off, off), -1).reshape(-1, 2), 0, 1)
    want = np.asarray(ward_retro(jnp.float32(0.1), hbsab.square_to_hemi(jnp.asarray(pts, jnp.float32)))).mean()
    assert got[0, j] == pytest.approx(want, rel=1e-4)
    centre = float(ward_retro(jnp.float32(0.1), hbsab.square_to_hemi(jnp.asarray(uv[j]))))
    assert got[0, j] < 0.95 * centre        # the peak entry's average is below its centre value
    want = 2.0 * np.asarray(ward_retro(jnp.float32(0.4), hbsab.square_to_hemi(jnp.asarray(pts, jnp.float32)))).mean()
    assert got[1, j] == pytest.approx(want, rel=1e-4)   # rho scales the lobe


def test_split_units_partition_the_nodes_leaves():
    P, N = _sphere(2000)
    tree = brdf_cut.build_tree(P, N, brdf_cut.CutConfig(min_leaf=16))
    nodes = np.array([tree.left[0], tree.right[tree.right[0]]])
    units = brdf_cut.split_units(tree, nodes, 100)
    size = tree.leaf_start[tree.leaf_hi] - tree.leaf_start[tree.leaf_lo]
    assert np.all(size[units] <= 100)
    assert np.all(np.diff(tree.leaf_lo[units]) > 0)
    covered = np.concatenate([np.arange(tree.leaf_lo[u], tree.leaf_hi[u]) for u in units])
    want = np.concatenate([np.arange(tree.leaf_lo[n], tree.leaf_hi[n]) for n in nodes])
    assert np.array_equal(covered, want)
    # Each unit is the largest that fits: its parent holds more than the cap.
    parent = {int(c): p for p in range(tree.n_nodes) for c in (tree.left[p], tree.right[p]) if c >= 0}
    assert all(size[parent[int(u)]] > 100 for u in units if int(u) not in nodes)


def test_cut_config_refuses_unknown_choices():
    for bad, field in (({"alpha_fit": "median"}, "alpha_fit"), ({"pool": "some"}, "pool"),
                       ({"unreliable": "guess"}, "unreliable"), ({"smooth_band": -0.1}, "smooth_band"),
                       ({"smooth": float("nan")}, "smooth"), ({"smooth_neighbours": 0}, "smooth_neighbours"),
                       ({"profile_max_deg": 0.0}, "profile_max_deg")):
        with pytest.raises(ValueError, match=field):
            brdf_cut.CutConfig(**bad)
