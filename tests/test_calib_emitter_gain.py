"""The emitter's gain map (core/calib/emitter_gain.py): cells, the running means, the lookup,
the calibrate stage on the virtual Kinect's white sheet, and its use in BRDF fusion."""
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from appfusion.core.brdf import hbsab, synth
from appfusion.core.brdf.fusion import fuse_frame
from appfusion.core.calib import ir_response
from appfusion.core.calib.emitter_gain import (MIN_SAMPLES, EmitterGain, EmitterGrid, GainAccumulator,
                                               ray_depths)

K = np.array([[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]])


def test_the_grid_spans_the_camera_and_the_parallax_with_cells_a_pixel_wide():
    g = EmitterGrid.for_camera(K, (488, 640), 0.075, z_min_m=0.3)
    # 580 * 0.075 / 0.3 = 145 px of parallax: 146 + 8 on each side
    assert (g.width, g.height, g.f_px) == (948, 504, 580.0)
    assert g.width % 2 == 0 and EmitterGrid.for_camera(K, (487, 641), 0.075).height % 2 == 0
    u, v = np.array([0, 473, 947, 10]), np.array([0, 251, 503, 7])
    z = np.array([0.4, 1.0, 2.5, 0.7])
    p = np.stack([(u - 473.5) / 580 * z, (v - 251.5) / 580 * z, z], 1)    # cell centres
    np.testing.assert_array_equal(g.cells(p), v * 948 + u)
    off = np.array([[0.0, 0.0, -1.0], [5.0, 0.0, 1.0], [0.0, -5.0, 1.0]])   # behind, beyond the edges
    np.testing.assert_array_equal(g.cells(off), [-1, -1, -1])


def test_the_cells_of_pixels_are_those_of_the_points_on_their_rays():
    g = EmitterGrid.for_camera(K, (488, 640), 0.075)
    e = np.array([0.075, 0.0, 0.0])
    # pixel (320, 244) at 0.5 m: tangent 0.5 / 580 - 0.15 across, 0.5 / 580 down: cell (387, 252)
    assert g.cells_of_pixels(np.array([[320, 244]]), np.array([0.5]), K, e)[0] == 252 * 948 + 387
    rng = np.random.default_rng(0)
    pix = np.stack([rng.integers(0, 640, 2000), rng.integers(0, 488, 2000)], 1)
    z = rng.uniform(0.3, 2.0, 2000)
    p = np.stack([(pix[:, 0] - K[0, 2]) / K[0, 0] * z, (pix[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1) - e
    assert np.mean(g.cells_of_pixels(pix, z, K, e) == g.cells(p)) > 0.999   # float32 against float64
    assert g.cells_of_pixels(np.array([[0, 0]]), np.array([0.0]), K, e)[0] == -1   # no depth: no cell


def test_ray_depths_read_the_depth_frame_on_each_ir_pixels_ray():
    K_d = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])   # the IR image's rows 4..483
    depth = np.zeros((480, 640), np.float32)
    depth[10, 20], depth[0, 639] = 0.61, 0.72
    pix = np.array([[20, 14], [639, 4], [5, 5], [0, 487]])   # the last two: a hole, off the depth image
    np.testing.assert_allclose(ray_depths(depth, pix, K, K_d, np.array([1.0, 2.0, 0.33, 0.44])),
                               [0.61, 0.72, 0.33, 0.44], rtol=1e-6)


def test_the_accumulator_recovers_a_pattern_up_to_its_mean():
    rng = np.random.default_rng(0)
    grid = EmitterGrid(100.0, 40, 30)
    g_true = (rng.gamma(1.6, 2.8, grid.height * grid.width) + 3.4) / 57.7
    acc = GainAccumulator(grid)
    n_of = rng.integers(0, 12, g_true.size)       # some cells seen fewer than MIN_SAMPLES times
    for view in range(12):
        cells = np.flatnonzero(n_of > view)
        s = 5.0 * g_true[cells] * (1 + 0.05 * rng.normal(size=len(cells)))
        s[:3] = np.nan                              # left out, not summed
        acc.add(np.concatenate([cells, [-1]]), np.concatenate([s, [1e9]]))
    gm = acc.finish()
    assert gm.gain.shape == gm.n_samples.shape == (30, 40) and gm.f_px == 100.0
    measured = (gm.n_samples >= MIN_SAMPLES).ravel()
    assert 0.5 < gm.measured_share < 0.8
    np.testing.assert_allclose(gm.gain.ravel()[measured].mean(), 1.0, rtol=1e-5)
    rel = g_true[measured] / g_true[measured].mean()
    err = gm.gain.ravel()[measured] / rel - 1
    assert np.abs(err).max() < 0.12 and np.median(np.abs(err)) < 0.02
    assert (gm.gain.ravel()[~measured] == 1).all()
    # the lookup: the measured cells, and 1 off the grid
    j = int(np.flatnonzero(measured)[0])
    v, u = divmod(j, grid.width)
    p = np.array([[(u - 19.5) / 100, (v - 14.5) / 100, 1.0], [0.0, 0.0, -1.0]])
    np.testing.assert_allclose(gm.at(grid.cells(p)), [gm.gain.ravel()[j], 1.0])


def test_the_accumulator_needs_samples():
    with pytest.raises(ValueError, match="enough sheet samples"):
        GainAccumulator(EmitterGrid(100.0, 4, 4)).finish()


def test_sheet_view_names_the_cell_of_each_sheet_point():
    K_d = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])
    e = np.array([0.075, 0.0, 0.0])
    grid = EmitterGrid.for_camera(K, (488, 640), 0.075)
    v = ir_response.sheet_view(np.full((488, 640), 200.0), np.full((480, 640), 0.8, np.float32), K, K_d, e,
                               step=1, grid=grid)
    assert v.cells.shape == v.counts.shape and (v.cells >= 0).all()
    # a fronto-parallel sheet at 0.8 m: pixel column c lands in emitter column c + 154 - 580 * 0.075 / 0.8
    cols = v.cells % grid.width
    assert set(np.unique(np.diff(np.unique(cols)))) == {1}
    assert cols.min() == int(np.rint(0 - 319.5 + 473.5 - 580 * 0.075 / 0.8))
    assert ir_response.sheet_view(np.full((488, 640), 200.0), np.full((480, 640), 0.8, np.float32), K, K_d,
                                  e).cells.shape == (0,)


def test_fusion_divides_the_gain_out_of_each_sample():
    P, N = synth.sphere_cap(2000)
    F = hbsab.local_frames(N)
    leaf = jnp.asarray((np.arange(len(P)) % 10).astype(np.int32))
    seen, counts, cam, em = next(synth.ir_frames(P, N, F, np.full(len(P), 0.2, np.float32), 1, seed=4))
    g = np.random.default_rng(5).uniform(0.5, 2.0, len(seen)).astype(np.float32)
    lit = synth.BG + (counts - synth.BG) * g ** synth.GAMMA   # the same samples under a gain g

    def fused(c, gain):
        return np.asarray(fuse_frame(jnp.asarray(hbsab.empty(10, 16)), jnp.asarray(P), jnp.asarray(F), leaf,
                                     jnp.asarray(seen.astype(np.int32)), jnp.asarray(c.astype(np.float32)),
                                     jnp.ones(len(seen), bool), jnp.asarray(cam), jnp.asarray(em),
                                     jnp.float32(synth.BG), jnp.float32(synth.GAMMA), res=16, min_cos=0.15,
                                     bistatic=True, saturation=1e9, gain=gain))

    plain, divided = fused(counts, None), fused(lit, jnp.asarray(g))
    assert plain[..., hbsab.W].sum() > 0
    np.testing.assert_allclose(divided, plain, rtol=2e-4, atol=1e-4)
    assert not np.allclose(fused(lit, None), plain, rtol=0.05)


def test_the_calibrate_stage_measures_the_virtual_emitters_pattern(tmp_path):
    from appfusion.core.calib.stage import run_calibrate
    from appfusion.core.recording.reader import RecordingSource
    from appfusion.core.session import Settings, StageContext
    from appfusion.core.simulate.session import simulate_recording

    src = RecordingSource(simulate_recording("white-sheet", tmp_path / "w.afrec", seed=3, frames=50))
    gen = run_calibrate(StageContext("calibrate", src, Settings(), {}))
    try:
        while True:
            next(gen)
    except StopIteration as stop:
        res = stop.value
    assert abs(res.gamma - 0.9) <= 0.03 and abs(res.background - 8.0) <= 1.0
    gm = res.gain_map()
    assert gm is not None and gm.measured_share > 0.5
    # the truth: the simulator's pattern, on the same cells (both centred, a pixel wide)
    truth = np.load(src.path / "groundtruth" / "emitter.npz")["gain"]
    dv, du = ((np.array(truth.shape) - gm.gain.shape) // 2)
    t = truth[dv:dv + gm.gain.shape[0], du:du + gm.gain.shape[1]]
    m = gm.n_samples >= MIN_SAMPLES
    err = gm.gain[m] / (t[m] / t[m].mean()) - 1
    assert np.median(np.abs(err)) < 0.03 and np.corrcoef(gm.gain[m], t[m])[0, 1] > 0.99
    # a scan's recording without the sheet reads it from the one named, of the same Kinect only
    scan = SimpleNamespace(meta={"phases": [{"name": "geometry"}], "device": {"serial": "VIRTUAL-3"}})
    opts = {"calibrate": {"recording": str(src.path), "emitter_gain": False}}
    gen = run_calibrate(StageContext("calibrate", scan, Settings(options=opts), {}))
    try:
        while True:
            next(gen)
    except StopIteration as stop:
        assert stop.value.recording == str(src.path) and stop.value.serial == "VIRTUAL-3"
    scan.meta["device"]["serial"] = "A00364911234045A"
    with pytest.raises(ValueError, match="calibrate.recording.*VIRTUAL-3.*A00364911234045A"):
        next(run_calibrate(StageContext("calibrate", scan, Settings(options=opts), {})))
    for bad, why in ((tmp_path / "none.afrec", "no such recording"), (tmp_path / "scan.afrec", "no calibrate phase")):
        if why == "no calibrate phase":
            simulate_recording("three-materials", bad, seed=3, frames=20)
        with pytest.raises(ValueError, match=why):
            next(run_calibrate(StageContext("calibrate", scan, Settings(options={"calibrate": {"recording": str(bad)}}),
                                            {})))
    with pytest.raises(ValueError, match="calibrate.emitter_gain='no'"):
        gen = run_calibrate(StageContext("calibrate", src, Settings(options={"calibrate": {"emitter_gain": "no"}}), {}))
        while True:
            next(gen)
    # without the map: the same response, no cells
    gen = run_calibrate(StageContext("calibrate", src, Settings(options={"calibrate": {"emitter_gain": False}}), {}))
    try:
        while True:
            next(gen)
    except StopIteration as stop:
        assert stop.value.gain_map() is None and stop.value.gamma == res.gamma
