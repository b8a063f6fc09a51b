"""Virtual Kinect sessions: determinism, phases and streams, raw byte streams against the real
device's, recordings that pass both validators."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from appfusion.core.calib.depth import depth_to_metres
from appfusion.core.frames import FrameSource, paired_with_depth
from appfusion.core.kinect.decode import bayer_from_bytes, unpack_depth11, unpack_ir10
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording
from appfusion.core.simulate.session import PRESETS, VirtualKinect, simulate_recording

from conftest import shared_path


@pytest.fixture(scope="module")
def vk():
    return VirtualKinect("three-materials", seed=5, frames=16)


def test_presets_named_in_the_issue():
    assert {"three-materials", "fig7-ball", "diffuse-only", "spot", "bunny", "white-sheet"} <= set(PRESETS)


def test_phases_streams_and_timing(vk):
    assert isinstance(vk, FrameSource)
    entries = [(vk.shots[k].phase, s, vk.shots[k].t) for _, k, s in vk.entries]
    assert [p["name"] for p in vk.meta["phases"]] == ["environment", "geometry", "reflectance", "albedo"]
    assert 12 <= len(entries) <= 20
    by_t = {}
    for ph, s, t in entries:
        by_t.setdefault(t, set()).add(s)
    assert all(not {"rgb", "ir"} <= ss for ss in by_t.values())  # paper §8: never together
    assert {"depth", "ir"} in [ss for ss in by_t.values()] and {"depth", "rgb"} in [ss for ss in by_t.values()]
    ts = [t for _, _, t in entries]
    assert ts == sorted(ts)
    # timestamps sit on the 30 fps clock
    assert np.allclose(np.asarray(ts) * 30, np.rint(np.asarray(ts) * 30), atol=1e-6)
    pairs = list(paired_with_depth(vk.frames(phase="reflectance")))
    assert pairs and all(d.t == i.t for d, i in pairs)
    for T in (vk.pose(i) for i in range(len(vk))):
        d = np.linalg.norm(T[:3, 3] - [0, 0, 0.06])
        assert 0.35 < d < 1.05


def test_deterministic_per_seed_and_start(vk):
    other = VirtualKinect("three-materials", seed=5, frames=16)
    a = next(vk.frames(phase="albedo", streams=("rgb",)))
    b = next(other.frames(start=a.i))
    assert a.i == b.i and np.array_equal(a.data, b.data)
    c = next(VirtualKinect("three-materials", seed=6, frames=16).frames(start=a.i))
    assert not np.array_equal(a.data, c.data)


def test_raw_frames_have_the_real_devices_layout(vk, real_raw_dir):
    real = {"depth": (real_raw_dir / "depth.11bit.raw").read_bytes(),
            "ir": (real_raw_dir / "infrared.10bit.raw").read_bytes(),
            "rgb": (real_raw_dir / "bayer.raw").read_bytes()}
    decode = {"depth": unpack_depth11, "ir": unpack_ir10, "rgb": bayer_from_bytes}
    sim = {}
    for stream, t, data in vk.raw_frames(phase="environment"):
        sim.setdefault(stream, data)
        if len(sim) == 2:
            break
    sim["ir"] = next(vk.raw_frames(start=[i for i, k, s in vk.entries if s == "ir"][0]))[2]
    for s in ("depth", "ir", "rgb"):
        assert len(sim[s]) == len(real[s]), s
        a, b = decode[s](real[s]), decode[s](sim[s])
        assert a.shape == b.shape and a.dtype == b.dtype
        first = next(vk.frames(streams=(s,)))
        assert np.array_equal(b, first.data)
    # both decode to plausible images: depth holes are 2047, IR fits 10 bits
    for img in (decode["depth"](real["depth"]), decode["depth"](sim["depth"])):
        z = depth_to_metres(img, vk.meta["depth"])
        assert img.max() == 2047 and 0.01 < (img == 2047).mean() < 0.9 and 0.3 < z[z > 0].min() < z.max() < 6
    for img in (decode["ir"](real["ir"]), decode["ir"](sim["ir"])):
        assert img.max() <= 1023 and 2 < np.median(img) < 200


def test_recording_passes_both_validators(tmp_path):
    rec = simulate_recording("three-materials", tmp_path / "s.afrec", seed=1, frames=12)
    assert validate_recording(rec, groundtruth=True) == []
    tool = shared_path("tools", "validate_recording.py")
    r = subprocess.run([sys.executable, str(tool), str(rec), "--groundtruth"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    src = RecordingSource(rec)
    vk = VirtualKinect("three-materials", seed=1, frames=12)
    start = len(src) - 3
    for a, b in zip(src.frames(start=start), vk.frames(start=start)):
        assert (a.i, a.t, a.phase, a.stream) == (b.i, b.t, b.phase, b.stream) and np.array_equal(a.data, b.data)
    gt = src.groundtruth
    assert len(gt.poses) == len(src) and np.allclose(gt.poses[3], vk.pose(3))
    assert [m["alpha"] for m in gt.materials] == [0.05, 0.2, 0.5]
    assert gt.environment.shape == (256, 512, 3) and gt.ball["radius_m"] == 0.05
    assert gt.object["vertices"][:, 2].min() >= -1e-9 and gt.json("board.json")["white_rho_d"][0] == 0.8
    rgb = [e["i"] for e in src.entries if e["stream"] == "rgb"]
    assert all(len(gt.jsonl("poses.jsonl")[i]["rgb_gain"]) == 3 for i in rgb)


def test_rendering_in_worker_processes_writes_the_same_recording(tmp_path):
    a = simulate_recording("three-materials", tmp_path / "a.afrec", seed=2, frames=16)
    b = simulate_recording("three-materials", tmp_path / "b.afrec", seed=2, frames=16, workers=2)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "recording.json")
    assert len(files) > 16 and files == sorted(p.relative_to(b) for p in b.rglob("*")
                                               if p.is_file() and p.name != "recording.json")
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    meta = [json.loads((r / "recording.json").read_text()) for r in (a, b)]
    for m in meta:
        m.pop("created")
    assert meta[0] == meta[1]


def test_white_sheet_session(tmp_path):
    rec = simulate_recording("white-sheet", tmp_path / "w.afrec", seed=0, frames=20)
    assert validate_recording(rec, groundtruth=True) == []
    src = RecordingSource(rec)
    ir = list(src.frames(streams=("ir",)))
    off = [f for f in ir if f.extra.get("emitter") == "off"]
    assert off and len(off) < len(ir)
    assert abs(np.median(np.stack([f.data for f in off])) - 8) <= 1
    on = next(f for f in ir if f.extra["emitter"] == "on")
    assert np.median(on.data) > 50


@pytest.mark.parametrize("preset", ["fig7-ball", "diffuse-only", "spot", "bunny"])
def test_other_presets_render(preset, meshes_dir):
    vk = VirtualKinect(preset, seed=0, frames=8)
    gt = vk.groundtruth()
    size = np.ptp(gt["object"]["vertices"], axis=0)
    assert 0.08 <= size.max() <= 0.30 + 1e-9 and gt["object"]["vertices"][:, 2].min() > -1e-9
    assert len(gt["materials"]) == int(gt["object"]["cluster"].max()) + 1
    f = next(vk.frames(phase="albedo", streams=("rgb",)))
    assert f.data.shape == (480, 640) and f.data.dtype == np.uint8 and f.data.std() > 1


def test_the_full_session_samples_the_sweeps_finer_than_they_count():
    from collections import Counter

    vk_full = VirtualKinect("three-materials", seed=0)
    full = Counter(s.phase for s in vk_full.shots)
    assert full == {"environment": 240, "geometry": 80, "reflectance": 240, "albedo": 180}
    assert len(vk_full) == 2 * sum(full.values())
    # The albedo sweep keeps every second sensor frame of its 12 s.
    t = np.array([s.t for s in vk_full.shots if s.phase == "albedo"])
    np.testing.assert_allclose(np.diff(t), 2 / 30, atol=1e-9)
    assert abs(t[-1] - t[0] + 2 / 30 - 12.0) < 1e-6
    # A 120-frame budget is shared as if the ball's sweep were 40 shots, and its 10 shots are
    # the first quarter of that 40-shot sweep: reduced sessions keep their make-up.
    small = VirtualKinect("three-materials", seed=0, frames=120)
    assert Counter(s.phase for s in small.shots) == {"environment": 10, "geometry": 20, "reflectance": 15,
                                                     "albedo": 15}
    ball = np.stack([s.T_board_depth[:3, 3] for s in small.shots if s.phase == "environment"])
    ball_full = np.stack([s.T_board_depth[:3, 3] for s in VirtualKinect("three-materials", seed=0).shots
                          if s.phase == "environment"])
    # Shot k of 40 sits half a 240-shot step from shot 6k + 3 of the full sweep (a few mm).
    np.testing.assert_allclose(ball, ball_full[6 * np.arange(10) + 3], atol=0.01)
    # Its albedo sweep keeps every sixth sensor frame and its reflectance sweep every ninth, as
    # before the full ones were sampled finer; the full reflectance sweep keeps every second.
    np.testing.assert_allclose(np.diff([s.t for s in small.shots if s.phase == "albedo"]), 6 / 30, atol=1e-9)
    np.testing.assert_allclose(np.diff([s.t for s in small.shots if s.phase == "reflectance"]), 9 / 30, atol=1e-9)
    np.testing.assert_allclose(np.diff([s.t for s in vk_full.shots if s.phase == "reflectance"]), 2 / 30, atol=1e-9)
