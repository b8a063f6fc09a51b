"""The albedo stage on a synthetic flat scene with a known answer, and its resume."""
import types

import numpy as np
import pytest

from appfusion.core.appearance.stage import (AlbedoResult, _Frames, even_rates, fill_level, per_cluster_draw, rho_s_draw,
                                             run_albedo, uncertain_messages)
from appfusion.core.frames import Frame
from appfusion.core.kinect.decode import demosaic_grbg, photosite_means
from appfusion.core.recording.writer import default_meta
from appfusion.core.session import Settings, StageContext

N_SHOTS = 6


STRIPE_M = 0.0035     # the width of the striped scene's red stripes, about 3 px at 0.6 m


def red_stripes(x_board: np.ndarray) -> np.ndarray:
    """The striped scene's red code at board x (...): 102 +- 40 in stripes along y."""
    return np.where(np.floor(x_board / STRIPE_M) % 2 == 0, 142, 62)


class FlatScene:
    """A camera 0.6 m above the board looking down; every RGB pixel reads 0.4 (the markers
    too), so calibrated L = 1 and, under a uniform environment of radiance 2, rho_d = 0.5.
    A 40 x 40 pixel block is saturated.

    ``striped``: the frames are GRBG mosaics instead, unsaturated, and the board within 7 cm of
    the centre has red stripes (:func:`red_stripes`): rho_d's red there is 0.5 x code / 102."""

    def __init__(self, striped: bool = False):
        self.striped = striped
        self.meta = default_meta(depth_encoding="depth-mm", rgb_encoding="bayer-grbg" if striped else "rgb",
                                 phases=[{"name": "geometry"}, {"name": "albedo"}])
        self.poses = {}
        for k in range(N_SHOTS):
            T = np.eye(4)
            T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
            T[:3, 3] = [0.004 * k, 0.0, 0.6]
            self.poses[2 * k] = T

    def frames(self, phase=None, streams=None, start=0):
        for k in range(N_SHOTS):
            for j, s in enumerate(("depth", "rgb")):
                i = 2 * k + j
                if i < start or (streams and s not in streams) or phase not in (None, "albedo"):
                    continue
                if s == "depth":
                    data = np.full((480, 640), 600, np.uint16)
                elif self.striped:
                    data = np.full((480, 640), 102, np.uint8)
                    # the board under each pixel centre: 0.6 m (col - cx) / f + the RGB camera's x
                    T_board_rgb = self.poses[2 * k] @ np.asarray(self.meta["rgb"]["T_depth_rgb"])
                    x = (np.arange(640) - 319.5) * 0.6 / 525.0 + T_board_rgb[0, 3]
                    red = np.where(np.abs(x) < 0.07, red_stripes(x), 102).astype(np.uint8)
                    data[0::2, 1::2] = red[1::2]                  # GRBG: R at even rows, odd columns
                else:
                    data = np.full((480, 640, 3), 102, np.uint8)
                    data[200:240, 300:340] = 255
                yield Frame(i, k / 30.0, "albedo", s, data)


def _ctx(integrator="fast", checkpoint=None, checkpoint_every=2, striped=False, **albedo_options):
    g = np.linspace(-0.05, 0.05, 20)
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1).astype(np.float32)
    pts = np.concatenate([pts, [[0.0, 0.0, -0.3]]]).astype(np.float32)  # hidden below the board
    nrm = np.tile(np.float32([0, 0, 1]), (len(pts), 1))
    src = FlatScene(striped)
    geo = types.SimpleNamespace(points_board=pts, normals_board=nrm, frame_ids=np.array(sorted(src.poses)),
                                T_board_depth=np.stack([src.poses[i] for i in sorted(src.poses)]))
    k = int(albedo_options.pop("clusters", 1))
    refl = types.SimpleNamespace(labels=(np.arange(len(pts)) % k).astype(np.int32),
                                 alpha=np.float32([0.2, 0.05, 0.5][:k]))
    env = types.SimpleNamespace(env_squares=np.full((2, 32, 32, 3), 2.0, np.float32))
    st = Settings(n_points=1000, integrator=integrator,
                  options={"albedo": {"checkpoint_every": checkpoint_every, **albedo_options}})
    return StageContext("albedo", src, st, {"geometry": geo, "reflectance": refl, "environment": env},
                        checkpoint=checkpoint)


def _run(gen, stop_after=None):
    n = 0
    try:
        while True:
            p = next(gen)
            n += 1
            if stop_after is not None and n >= stop_after:
                return None, p
    except StopIteration as e:
        return e.value, None


@pytest.mark.parametrize("integrator", ["fast", "exact"])
def test_flat_scene_known_albedo(integrator):
    ctx = _ctx(integrator)
    res, _ = _run(run_albedo(ctx))
    assert isinstance(res, AlbedoResult) and res.integrator == integrator
    seen = res.seen_count > 0
    assert 0.8 < seen[:-1].mean() < 1.0 and not seen[-1]  # the saturated block hides some
    assert np.allclose(res.rho_d[seen], 0.5, rtol=0.03)
    assert np.all(res.rho_d[~seen] == 0) and np.all(np.isfinite(res.rho_d))
    assert res.n_saturated > 0 and res.n_no_reference == 0 and res.n_frames == N_SHOTS
    # Everything is diffuse here: L - D rho_d ~ 0 leaves rho_s ~ 0.
    assert np.all(res.rho_s < 0.05) and res.rho_s_count[0] > 0
    assert res.rho_s_sigma.shape == (1, 3) and np.all(np.isfinite(res.rho_s_sigma)) and np.all(res.rho_s_sigma >= 0)
    assert any("never seen" in w for w in ctx.warnings)


def test_samples_read_each_channel_from_its_photosites():
    ctx = _ctx(striped=True)
    src, geo = ctx.source, ctx.results["geometry"]
    depth_fr, rgb_fr = list(src.frames("albedo", ("depth", "rgb")))[2:4]
    T_board_rgb = src.poses[depth_fr.i] @ np.asarray(src.meta["rgb"]["T_depth_rgb"])
    rgb8 = demosaic_grbg(rgb_fr.data)
    for photosites, sigma_px in (("rb", 0.0), ("", 0.7), ("rgb", 0.7)):
        idx, L, _, counts = _Frames(ctx, geo, 0.3, photosites, sigma_px).samples(depth_fr, rgb_fr)
        assert len(idx) == len(geo.points_board) - 1 and counts == {"no_reference": 0, "saturated": 0}
        # looking straight down from 0.6 m: col = cx + f (x - x_cam) / 0.6, row = cy - f (y - y_cam) / 0.6
        p = geo.points_board[idx]
        uv = np.stack([319.5 + 525.0 * (p[:, 0] - T_board_rgb[0, 3]) / 0.6,
                       239.5 - 525.0 * (p[:, 1] - T_board_rgb[1, 3]) / 0.6], 1)
        col, row = np.floor(uv + 0.5).astype(int).T
        for ch in range(3):
            code = photosite_means(rgb_fr.data, uv, (ch,), sigma_px)[:, 0] if "rgb"[ch] in photosites else rgb8[row, col, ch]
            np.testing.assert_allclose(L[:, ch], code / 102.0, rtol=1e-4)   # the markers read 102
    with pytest.raises(ValueError, match="photosite_sigma_px=-1"):
        _Frames(ctx, geo, 0.3, "rgb", -1.0)


def test_red_is_read_from_its_photosites():
    # The demosaic's red between two red photosites is their mean, which blurs stripes 3 px
    # wide; the photosites' own weights fall off within a pixel of the point. rho_d is the median
    # of pass 1 (no rho_s: the stripes' change from frame to frame is no highlight).
    res = {}
    for photosites in ("rgb", ""):
        r, _ = _run(run_albedo(_ctx(striped=True, photosites=photosites, refine=0, percentile=0.5)))
        res[photosites] = r
    pts = _ctx().results["geometry"].points_board[:-1]
    truth = 0.5 * red_stripes(pts[:, 0]) / 102.0
    err = {k: np.sqrt(np.mean((r.rho_d[:-1, 0] - truth) ** 2)) for k, r in res.items()}
    assert err["rgb"] < 0.5 * err[""]       # 0.026 against 0.073
    # green and blue are uniform: 0.5 either way
    assert np.allclose(res["rgb"].rho_d[:-1, 1:], 0.5, rtol=0.03) and np.allclose(res[""].rho_d[:-1, 1:], 0.5, rtol=0.03)
    with pytest.raises(ValueError, match="photosites='rx'"):
        _run(run_albedo(_ctx(photosites="rx")))


def test_uncertain_rho_s_is_named_with_its_error():
    rho = np.float32([[0.28, 0.28, 0.28], [0.25, 0.24, 0.20], [0.01, 0.01, 0.01]])
    sigma = np.float32([[0.002, 0.002, 0.002], [0.02, 0.02, 0.03], [0.002, 0.002, 0.002]])
    msgs = uncertain_messages(rho, sigma)
    # cluster 1: 0.03 of 0.25 is 12 %; cluster 2's lobe is too faint to call uncertain
    assert len(msgs) == 1 and msgs[0].startswith("albedo: cluster 1:") and "12 %" in msgs[0]
    assert "highlight" in msgs[0] and "0.250 / 0.240 / 0.200" in msgs[0]


def test_every_frame_reaches_the_rho_s_sums():
    # Each frame's samples are added one frame late; the pass's last frame too, with no
    # checkpoint after it. The per-frame budget exceeds the points in view, so all count.
    res, _ = _run(run_albedo(_ctx(checkpoint_every=4)))
    assert res.rho_s_count.sum() == res.seen_count.sum() > 0


@pytest.mark.parametrize("rho_s_pass", [1, 4])    # passes: rho_d, rho_s, rho_s (robust), rho_d, rho_s
def test_resume_from_checkpoint_gives_the_same_result(rho_s_pass):
    full, _ = _run(run_albedo(_ctx()))
    ctx = _ctx()
    _, last = _run(run_albedo(ctx), stop_after=rho_s_pass * N_SHOTS + 3)  # inside a rho_s pass
    assert last.preview == {} or "colour" in last.preview
    ck = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in ctx.checkpoint.items()}
    assert ck["pass"] == rho_s_pass
    resumed, _ = _run(run_albedo(_ctx(checkpoint=ck)))
    assert np.allclose(resumed.rho_d, full.rho_d) and np.allclose(resumed.rho_s, full.rho_s, atol=1e-6)
    assert resumed.rho_s_count.tolist() == full.rho_s_count.tolist()


def test_rgb_labels_pass_resumes_and_keeps_labels_the_frames_cannot_tell():
    # Two clusters on a flat, diffuse scene: no sample favours either lobe, so no point moves;
    # passes rho_d, rho_s, rho_s, rho_d, rho_s, labels, rho_s, stopped inside the labels pass.
    full, _ = _run(run_albedo(_ctx(clusters=2, rgb_labels=0.5)))
    assert full.n_relabelled == 0 and full.labels.tolist() == (np.arange(len(full.labels)) % 2).tolist()
    ctx = _ctx(clusters=2, rgb_labels=0.5)
    _run(run_albedo(ctx), stop_after=5 * N_SHOTS + 3)
    ck = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in ctx.checkpoint.items()}
    assert ck["pass"] == 5 and ck["lab_w"].sum() > 0
    resumed, _ = _run(run_albedo(_ctx(checkpoint=ck, clusters=2, rgb_labels=0.5)))
    assert np.allclose(resumed.rho_s, full.rho_s, atol=1e-6) and resumed.labels.tolist() == full.labels.tolist()
    # off by default: the result carries no labels of its own
    assert len(_run(run_albedo(_ctx(clusters=2)))[0].labels) == 0
    with pytest.raises(ValueError, match="rgb_labels"):
        _run(run_albedo(_ctx(rgb_labels=-1)))


def test_missing_environment_is_reported():
    ctx = _ctx()
    del ctx.results["environment"]
    res, _ = _run(run_albedo(ctx))
    assert res is None and "environment" in ctx.warnings[0]


def _draw_by_definition(labels, budget, priority):
    """The first ``budget`` samples ordered by (rank of the priority within the cluster, priority)."""
    rank = np.empty(len(labels), int)
    for k in np.unique(labels):
        mem = np.flatnonzero(labels == k)
        rank[mem[np.argsort(priority[mem])]] = np.arange(len(mem))
    return np.array(sorted(range(len(labels)), key=lambda j: (rank[j], priority[j]))[:budget], int)


def test_per_cluster_draw_is_the_rank_then_priority_order():
    rng = np.random.default_rng(7)
    for _ in range(300):
        k = int(rng.integers(1, 7))
        weights = rng.random(k) ** 3
        labels = rng.choice(k, size=int(rng.integers(0, 200)), p=weights / weights.sum())
        prio = rng.random(len(labels))
        budget = int(rng.integers(0, 220))
        got = per_cluster_draw(labels, budget, prio)
        assert got.tolist() == _draw_by_definition(labels, budget, prio).tolist(), (labels, budget)


def test_per_cluster_draw_fills_clusters_evenly():
    labels = np.array([0] * 90 + [1] * 8 + [2] * 30)
    prio = np.random.default_rng(3).random(len(labels))
    pick = per_cluster_draw(labels, 30, prio)
    assert len(np.unique(pick)) == 30
    # 8 of the small cluster, the other 22 split between the two large ones
    assert np.bincount(labels[pick], minlength=3).tolist() == [11, 8, 11]
    assert sorted(per_cluster_draw(labels, 500, prio)) == list(range(len(labels)))
    # within a cluster the lowest priorities go first
    big = np.flatnonzero(labels == 0)
    assert set(pick[labels[pick] == 0]) == set(big[np.argsort(prio[big])[:11]])
    # other priorities draw a different subset of the large cluster
    assert set(pick) != set(per_cluster_draw(labels, 30, np.random.default_rng(4).random(len(labels))))


def test_fill_level_and_even_rates():
    assert fill_level(np.array([10, 100, 1000]), 300) == pytest.approx(190.0)   # 10 + 100 + 190
    assert fill_level(np.array([10, 20]), 100) == 20.0                          # everything fits
    assert fill_level(np.zeros(0), 5) == 0.0
    # a frame of average make-up draws the budget: the small cluster whole, the others evenly
    rates = even_rates(np.array([10.0, 100.0, 1000.0, 0.0]), 300)
    assert np.allclose(rates, [1.0, 1.0, 190 / 1000, 0.0])
    assert np.isclose((rates * [10, 100, 1000, 0]).sum(), 300)


def test_rho_s_draws_at_one_rate_per_cluster_whatever_the_frame_shows():
    # A fixed share of each cluster in every frame, not a fixed count: frames that show little
    # of a cluster (grazing views of it) would otherwise weigh most in its rho_s.
    n = 5000
    frames = types.SimpleNamespace(N=np.tile(np.float32([0, 0, 1]), (n, 1)),
                                   view_dirs=lambda i, eye: np.tile(np.float32([0, 0, 1]), (len(i), 1)))
    integ = types.SimpleNamespace(specular=lambda nn, ww, cc: np.zeros((len(nn), 3), np.float32))
    labels = (np.arange(n) % 2).astype(np.int32)
    seen, D, rho_d = np.ones(n, bool), np.ones((n, 3), np.float32), np.zeros((n, 3), np.float32)
    rates = even_rates(np.array([250.0, 250.0]), 100)                     # 0.2 of each cluster
    drawn = []
    for m, seed in ((200, 1), (2000, 2)):                                 # a frame showing 10x more
        idx = np.arange(m)
        d = rho_s_draw(frames, integ, idx, np.ones((m, 3), np.float32), np.zeros(3, np.float32), seed,
                       seen, labels, D, rho_d, rates, 100)
        drawn.append(len(d.i))
        assert np.all(np.isin(d.i, idx)) and len(np.unique(d.i)) == len(d.i)
    assert 25 < drawn[0] < 60 and drawn[1] == 100      # 0.2 x 200; 0.2 x 2000, capped at the budget
