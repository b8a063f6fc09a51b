"""The reflectance and calibrate stages on a small synthetic recording (no simulator)."""
from types import SimpleNamespace

import numpy as np
import pytest

from appfusion.core.brdf import synth
from appfusion.core.brdf.stage import ReflectanceResult, highlight_seen_leaves, run_reflectance
from appfusion.core.calib.emitter_gain import EmitterGain
from appfusion.core.calib.stage import run_calibrate
from appfusion.core.frames import Frame
from appfusion.core.session import Session, Settings, StageContext, load_arrays
from test_geometry_scene import look_at

K_D = [[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]]
K_IR = [[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]]
R_M = 0.06


class SphereSource:
    """Depth + IR frames of a Ward sphere at the origin (alpha 0.15), analytic ray casting."""

    def __init__(self, n_pairs=12, phases=("geometry", "reflectance"), pattern=None, speckle=True):
        # pattern: an EmitterGain lighting the sphere, fixed in the emitter's frame; speckle:
        # a fresh random gain per pixel and frame (the paper's noisy source)
        self.pattern, self.speckle = pattern, speckle
        self.meta = {"depth": {"encoding": "depth-mm", "K": K_D, "width": 640, "height": 480},
                     "ir": {"K": K_IR, "width": 640, "height": 488}, "emitter": {"position_in_depth_m": [0.075, 0, 0]},
                     "phases": [{"name": p} for p in phases]}
        rng = np.random.default_rng(0)
        self.poses = []
        for k in range(n_pairs):
            az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(20, 80))
            eye = 0.45 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            self.poses.append(look_at(eye, np.zeros(3)))

    def _cast(self, T, K, h, w):
        v, u = np.mgrid[0:h, 0:w]
        d_cam = np.stack([(u - K[0][2]) / K[0][0], (v - K[1][2]) / K[1][1], np.ones((h, w))], -1)
        d = d_cam @ T[:3, :3].T
        o = T[:3, 3]
        b = d @ o
        a = (d * d).sum(-1)
        disc = b * b - a * (o @ o - R_M**2)
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
        return disc > 0, o + t[..., None] * d, t  # t is the depth (d_cam z = 1)

    def frames(self, phase=None, streams=None, start=0):
        if phase not in (None, "reflectance"):
            return
        for k, T in enumerate(self.poses):
            rng = np.random.default_rng([1, k])  # per frame, so a resumed read sees the same frames
            i = 2 * k
            if i < start:
                continue
            hit, _, t = self._cast(T, K_D, 480, 640)
            depth = np.where(hit, np.rint(t * 1000), 0).astype(np.uint16)
            hit_i, p, _ = self._cast(T, K_IR, 488, 640)
            n = p / R_M
            e = T[:3, :3] @ np.array([0.075, 0, 0]) + T[:3, 3]
            wi, wo = e - p, T[:3, 3] - p
            d_e = np.linalg.norm(wi, axis=-1)
            wi, wo = wi / d_e[..., None], wo / np.linalg.norm(wo, axis=-1, keepdims=True)
            h = wi + wo
            h /= np.linalg.norm(h, axis=-1, keepdims=True)
            ci, co, ch = (n * wi).sum(-1), (n * wo).sum(-1), (n * h).sum(-1)
            ok = hit_i & (ci > 0) & (co > 0)
            tan2 = (1 - ch**2) / np.maximum(ch**2, 1e-9)
            a = 0.15
            fr = 0.3 / np.pi + 0.1 * np.exp(-tan2 / a**2) / (4 * np.pi * a * a * np.sqrt(np.maximum(ci * co, 1e-9)))
            g = (rng.gamma(1.6, 2.8, ci.shape) + 3.4) / 57.7 if self.speckle else np.full(ci.shape, 0.137)
            if self.pattern is not None:
                p_e = (p.reshape(-1, 3) - T[:3, 3]) @ T[:3, :3] - np.array([0.075, 0, 0])
                g = g * self.pattern.at(self.pattern.grid.cells(p_e)).reshape(g.shape)
            x = np.where(ok, g * np.clip(ci, 0, None) * np.pi * fr / d_e**2, 0.0)
            ir = np.clip(np.rint(8 + 700 * x**0.9 + rng.normal(0, 1, x.shape)), 0, 1023).astype(np.uint16)
            tt = float(k)
            if streams is None or "depth" in streams:
                yield Frame(i, tt, "reflectance", "depth", depth)
            if streams is None or "ir" in streams:
                yield Frame(i + 1, tt, "reflectance", "ir", ir)


def _geometry(src, n=3000):
    P, N = synth.sphere_cap(n, R_M)
    return SimpleNamespace(points_board=P, normals_board=N, frame_ids=np.arange(len(src.poses)) * 2,
                           frame_times=np.arange(len(src.poses), dtype=np.float64),
                           T_board_depth=np.stack(src.poses))


def _run(gen):
    progress = []
    try:
        while True:
            progress.append(next(gen))
    except StopIteration as stop:
        return stop.value, progress


OPTS = {"reflectance": {"min_leaf": 16, "min_weight": 50.0, "refresh_every": 4, "checkpoint_every": 4}}


def test_reflectance_stage_fits_alpha_and_resumes(tmp_path):
    src = SphereSource()
    geo = _geometry(src)
    ctx = StageContext("reflectance", src, Settings(n_points=3000, n_clusters=1, options=OPTS), {"geometry": geo},
                       workdir=tmp_path)
    res, prog = _run(run_reflectance(ctx))
    assert isinstance(res, ReflectanceResult) and res.n_frames == 12
    assert "labels" in prog[3].preview and len(prog[3].preview["labels"]) == 3000
    assert bool(res.fit_ok[0]) and abs(float(res.alpha[0]) - 0.15) / 0.15 < 0.1, res.alpha
    assert any("no IR calibration" in w for w in ctx.warnings)
    assert np.isfinite(res.leaf_sums).all()
    # Each refresh says which points saw their own highlight: the side the sensor faced.
    seen = highlight_seen_leaves(res.leaf_sums, res.w_min)[res.leaf_of_point]
    np.testing.assert_array_equal(prog[-1].preview["highlight"], seen)
    assert 0.05 < seen.mean() < 0.95 and "highlight" in prog[3].preview, seen.mean()
    # Resume from the checkpoint after 8 frames: the same buffers at the end.
    ctx2 = StageContext("reflectance", src, ctx.settings, {"geometry": geo})
    gen = run_reflectance(ctx2)
    for _ in range(8):
        next(gen)
    ck = dict(ctx2.checkpoint)
    assert ck["next_frame"] == 16 and ck["n_frames"] == 8
    ctx3 = StageContext("reflectance", src, ctx.settings, {"geometry": geo}, checkpoint=ck)
    res3, _ = _run(run_reflectance(ctx3))
    assert res3.n_frames == 12
    np.testing.assert_allclose(res3.leaf_sums, res.leaf_sums, rtol=1e-4, atol=1e-3)


def test_the_stage_divides_the_emitters_measured_gain_out():
    from appfusion.core.calib.emitter_gain import EmitterGrid
    from appfusion.core.calib.stage import IrCalibrationResult

    grid = EmitterGrid.for_camera(np.array(K_IR), (488, 640), 0.075)
    rng = np.random.default_rng(7)
    t = rng.gamma(1.6, 2.8, (grid.height, grid.width)) + 3.4     # the paper's speckle, fixed per cell
    pattern = EmitterGain((t / t.mean()).astype(np.float32),
                          np.full((grid.height, grid.width), 60, np.int32), grid.f_px)
    calib = dict(gamma=0.9, k=1.6, theta=2.8, gain_c=700.0, background=8.0, noise_sigma=1.0, n_dark_frames=20,
                 distances_m=np.array([0.5, 0.9]))
    plain, lit = SphereSource(n_pairs=6, speckle=False), SphereSource(n_pairs=6, pattern=pattern, speckle=False)
    geo = _geometry(plain)
    settings = Settings(n_points=3000, n_clusters=1, options=OPTS)   # the map is divided out by default
    mapped = IrCalibrationResult(**calib, emitter_gain=pattern.gain, emitter_gain_samples=pattern.n_samples,
                                 emitter_gain_f_px=pattern.f_px)
    sums = {}
    for name, src, cal in (("plain", plain, IrCalibrationResult(**calib)), ("divided", lit, mapped),
                           ("kept", lit, IrCalibrationResult(**calib))):
        res, _ = _run(run_reflectance(StageContext("reflectance", src, settings,
                                                   {"geometry": geo, "calibrate": cal})))
        assert res.emitter_gain == (name == "divided")
        assert (name != "divided") == any("no emitter gain map" in m for m in res.messages)
        W = res.leaf_sums[..., 0]
        sums[name] = np.where(W > 2, res.leaf_sums[..., 1] / np.where(W > 0, W, 1), np.nan)
    # each entry's mean reflectance nearer what it is without the pattern: half the error
    # (the map's cells are read from millimetre depths: about 5 % of the samples, near a
    # cell's edge, read its neighbour, and the pattern saturates some highlight samples)
    both = np.isfinite(sums["plain"]) & np.isfinite(sums["divided"]) & np.isfinite(sums["kept"])
    ref = sums["plain"][both]
    err = {n: np.sqrt(np.mean((sums[n][both] - ref) ** 2)) / ref.mean() for n in ("divided", "kept")}
    assert err["divided"] < 0.6 * err["kept"], err
    # no calibration at all: the calibrate stage has said so, and the map adds no warning
    res, _ = _run(run_reflectance(StageContext("reflectance", plain, settings, {"geometry": geo})))
    assert not res.emitter_gain and not any("no emitter gain map" in m for m in res.messages)
    # turned off, a measured map is kept out
    off = Settings(n_points=3000, n_clusters=1, options={"reflectance": {**OPTS["reflectance"], "emitter_gain": False}})
    res, _ = _run(run_reflectance(StageContext("reflectance", lit, off, {"geometry": geo, "calibrate": mapped})))
    assert not res.emitter_gain and not any("no emitter gain map" in m for m in res.messages)
    with pytest.raises(ValueError, match="reflectance.emitter_gain='yes'"):
        _run(run_reflectance(StageContext("reflectance", plain, Settings(
            options={"reflectance": {"emitter_gain": "yes"}}), {"geometry": geo})))


def test_no_sample_is_read_beside_the_silhouette():
    # The sphere's outline is a depth edge: within edge_px of it a pixel of pose or surface
    # error moves the sample on or off the object.
    src = SphereSource(n_pairs=4)
    geo = _geometry(src)
    seen = {}
    for px in (0, 5):
        opts = {"reflectance": {**OPTS["reflectance"], "edge_px": px}}
        ctx = StageContext("reflectance", src, Settings(n_points=3000, n_clusters=1, options=opts), {"geometry": geo})
        _, prog = _run(run_reflectance(ctx))
        seen[px] = next(p.preview["coverage"] for p in reversed(prog) if "coverage" in p.preview)
    P = np.asarray(geo.points_board, np.float64)
    # grazing in a frame: the view ray meets the sphere within 5 px (at 0.45 m, 5 / 580 rad) of its
    # outline, and 1.5 px more for the pixel a point rounds to
    grazing = np.zeros(len(P), int)
    for T in src.poses:
        to_cam = T[:3, 3] - P
        dist = np.linalg.norm(to_cam, axis=1)
        cos_view = (P / R_M * to_cam).sum(1) / dist
        off_outline = np.arcsin(R_M / np.linalg.norm(T[:3, 3])) - np.arccos(np.clip(
            (to_cam @ T[:3, 3]) / (dist * np.linalg.norm(T[:3, 3])), -1, 1))
        grazing += (cos_view > 0) & (off_outline < 6.5 / 580)
    lost = seen[0] - seen[5]
    assert (lost >= 0).all() and lost.sum() > 0
    # what is lost is the samples near the outline, and nothing far from it
    assert lost[grazing == 0].sum() == 0 and lost.sum() <= grazing.sum()
    with pytest.raises(ValueError, match="reflectance.edge_px=-1"):
        _run(run_reflectance(StageContext("reflectance", src, Settings(
            options={"reflectance": {"edge_px": -1}}), {"geometry": geo})))


def test_refreshes_wait_for_frames_and_recording_time_and_a_cancel_keeps_what_was_fused(tmp_path):
    src = SphereSource()                           # 12 pairs, 1 s apart
    geo = _geometry(src)
    opts = {"reflectance": {**OPTS["reflectance"], "refresh_every": 2, "refresh_s": 3.0, "checkpoint_every": 100}}
    settings = Settings(n_points=3000, n_clusters=1, options=opts)
    ref, prog = _run(run_reflectance(StageContext("reflectance", src, settings, {"geometry": geo})))
    # frames fused at each refresh: at least 2 frames and 3 s of the recording after the last one
    assert [k + 1 for k, p in enumerate(prog[:-1]) if "labels" in p.preview] == [2, 5, 8, 11]
    assert "labels" in prog[-1].preview and ref.n_frames == 12
    # IR samples per point every 4 frames and at each refresh, counted up frame by frame
    cov = {k + 1: p.preview for k, p in enumerate(prog[:-1]) if "coverage" in p.preview}
    assert sorted(cov) == [2, 4, 5, 8, 11, 12]
    assert all(np.all(cov[a]["coverage"] <= cov[b]["coverage"]) for a, b in zip(sorted(cov), sorted(cov)[1:]))
    assert 0 < cov[4]["samples"] == cov[4]["coverage"].sum() < cov[12]["samples"] <= 12 * 3000

    sess = Session(src, settings, workdir=tmp_path)
    sess.results["geometry"], sess.done = geo, ["geometry"]
    sess.start("reflectance")
    for _ in range(6):
        sess.step(0.0)
    sess.cancel()                                  # no periodic checkpoint yet: the cancel writes one
    ck = load_arrays(tmp_path / "state" / "reflectance.checkpoint")
    assert (ck["n_frames"], ck["next_frame"], ck["refreshed_n"], ck["refreshed_t"]) == (6, 12, 5, 4.0)
    sess.start("reflectance")                      # resumes there, and refreshes where the whole run did
    resumed = []
    while sess.active:
        p = sess.step(0.0)            # None once the stage has returned
        if p is not None:
            resumed.append("labels" in p.preview)
    assert [6 + k + 1 for k, r in enumerate(resumed[:-1]) if r] == [8, 11]
    res = sess.results["reflectance"]
    assert res.n_frames == 12
    np.testing.assert_allclose(res.leaf_sums, ref.leaf_sums, rtol=1e-4, atol=1e-3)


def test_stages_without_their_phase_warn_and_return_none():
    src = SphereSource(n_pairs=1, phases=("geometry",))
    ctx = StageContext("reflectance", src, Settings(), {"geometry": _geometry(src, 1000)})
    res, prog = _run(run_reflectance(ctx))
    assert res is None and "no reflectance phase" in prog[-1].message and ctx.warnings
    ctx = StageContext("calibrate", src, Settings(), {})
    res, prog = _run(run_calibrate(ctx))
    assert res is None and "no calibrate phase" in prog[-1].message
    with pytest.raises(ValueError, match="geometry"):
        next(run_reflectance(StageContext("reflectance", src, Settings(), {})))
