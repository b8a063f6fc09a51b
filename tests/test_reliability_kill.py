"""Crash safety for real: SIGKILL at random points, during recording and during stages.

- Recording: a child records the emulated Kinect and is killed at random moments (not only
  right after a frame was queued, as tests/test_kinect_kill.py does). The recording then
  validates and every listed frame reads back equal to the bytes the device sent.
- Stages: a child runs a Session over a small virtual Kinect recording and is killed at
  random moments inside the stages; ``Session.resume`` then finishes the run, and the
  results equal an uninterrupted run's (to 1e-6: every stage is reproducible run to run,
  across processes and thread counts). Until the real stages land, the stand-in stages
  below checkpoint the way the contract asks (``ctx.save_checkpoint`` with ``next_frame``);
  ``test_kill_during_real_stages_then_resume`` runs the same check on the real ones and
  skips, with the reason, while they are missing.

APPFUSION_KILL_POINTS (default 3) sets how many random kill points each test tries; the long
run (docs/reliability.md) uses more.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from appfusion.core.kinect.decode import unpack_depth11
from appfusion.core.kinect.modes import DEPTH_11
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording
from appfusion.core.session import Progress, Session, Settings

HERE = Path(__file__).resolve().parent
POINTS = int(os.environ.get("APPFUSION_KILL_POINTS", "3"))
ENV = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")

RECORD_CHILD = r"""
import sys, numpy as np
from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import EmulatedKinect
from appfusion.core.kinect.live import LiveSource
from appfusion.core.kinect.modes import DEPTH_11
frame = lambda k: np.random.default_rng([11, k]).bytes(DEPTH_11.frame_bytes)
emu = EmulatedKinect({"depth": frame}, speed=0.5)           # 15 fps, endless
live = LiveSource(KinectDevice(emu.transport(), "1414", source="emulator"), sys.argv[1])
live.start(("depth",))
print("started", flush=True)
for fr in live.frames():
    print("frame", fr.i, flush=True)
"""


def _kill_after(cmd: list[str], delay_s: float, ready: str = "started", timeout_s: float = 90,
                must_kill: bool = True) -> list[str]:
    """Start ``cmd``, wait for a line starting with ``ready``, SIGKILL it ``delay_s`` later
    (a child that finishes first is fine unless ``must_kill``; its last line is then 'finished')."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=ENV)
    lines = []
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line.strip())
            if line.startswith(ready):
                time.sleep(delay_s)
                os.kill(p.pid, signal.SIGKILL)
                break
        out, _ = p.communicate(timeout=30)
        lines += out.splitlines()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    if must_kill or p.returncode != 0:
        assert p.returncode == -signal.SIGKILL, f"the child ended on its own ({p.returncode}): {lines[-3:]}"
    return lines


def sent_frame(k: int) -> np.ndarray:
    return unpack_depth11(np.random.default_rng([11, k]).bytes(DEPTH_11.frame_bytes))


def test_sigkill_recording_at_random_points(tmp_path):
    by_head = {sent_frame(k)[0, :16].tobytes(): k for k in range(200)}
    rng = np.random.default_rng(int(os.environ.get("APPFUSION_KILL_SEED", time.time_ns() % 2**31)))
    for n in range(POINTS):
        rec = tmp_path / f"k{n}.afrec"
        delay = float(rng.uniform(0.0, 2.0))
        lines = _kill_after([sys.executable, "-c", RECORD_CHILD, str(rec)], delay)
        served = [int(ln.split()[1]) for ln in lines if ln.startswith("frame ")]
        assert validate_recording(rec) == [], f"kill at +{delay:.2f} s"
        src = RecordingSource(rec)
        ids = [e["i"] for e in src.entries]
        assert ids == list(range(len(ids))) and ids[:len(served)] == served   # all the pipeline saw
        ks = []
        for fr in src.frames():
            # a paced device skips slots when the host is late, so find which feed frame it is
            k = by_head.get(fr.data[0, :16].tobytes())
            assert k is not None and np.array_equal(fr.data, sent_frame(k)), \
                f"frame {fr.i} damaged (kill at +{delay:.2f} s)"
            ks.append(k)
        assert ks == sorted(ks) and len(set(ks)) == len(ks)
        assert len(ids) >= len(served)


# ------------------------------------------------------------------ stages

@dataclass
class StandInResult:
    """What a stand-in stage computes: a running mean image and a sum, frame by frame."""

    mean_image: np.ndarray
    total: float
    n_frames: int


STANDIN_STREAMS = {"geometry": "depth", "reflectance": "ir", "albedo": "rgb"}


def standin_stage(stage: str, delay_s: float = 0.02):
    """A stage that folds one frame per unit of work into float64 running sums and saves a
    checkpoint after each (arrays in the npz, ``next_frame`` in the JSON, as real stages do)."""
    def run(ctx):
        prev = ctx.results.get("geometry") if stage != "geometry" else None
        ck = ctx.checkpoint or {}
        acc = np.asarray(ck.get("acc", np.zeros((8, 8))), np.float64)
        total, n = float(ck.get("total", 0.0)), int(ck.get("n", 0))
        start = int(ck.get("next_frame", 0))
        for fr in ctx.source.frames(phase=stage, streams=(STANDIN_STREAMS[stage],), start=start):
            img = np.asarray(fr.data, np.float64)
            small = img.reshape(8, img.shape[0] // 8, 8, -1).mean(axis=(1, 3)) if img.ndim == 2 else \
                img[:, :, 0].reshape(8, img.shape[0] // 8, 8, -1).mean(axis=(1, 3))
            acc = acc + np.sqrt(small + 1.0) / 7.0
            total += float(np.log1p(img).sum()) * (1.0 if prev is None else 1.0 + 1e-3 * prev.n_frames)
            n += 1
            time.sleep(delay_s)
            ctx.save_checkpoint({"acc": acc, "total": total, "n": n, "next_frame": fr.i + 1})
            yield Progress(stage, 0.5, f"frame {fr.i}")
        return StandInResult(acc / max(n, 1), total, n)
    return run


STANDINS = {s: standin_stage(s, 0.05) for s in STANDIN_STREAMS}

STAGE_CHILD = r"""
import sys
sys.path.insert(0, sys.argv[3])
import test_reliability_kill as m
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.session import Session
src = RecordingSource(sys.argv[1])
kind, work = sys.argv[4], sys.argv[2]
impl = m.STANDINS if kind == "standin" else None
import os
if os.path.isfile(os.path.join(work, "session.json")):
    sess = Session.resume(src, work, impl)
else:
    sess = Session(src, m.settings_for(kind, work), workdir=work, implementations=impl)
    sess.save()
print("started", flush=True)
for p in sess.run(m.stages_for(kind)):
    print("progress", p.stage, flush=True)
print("finished", flush=True)
"""

ALL_STAGES = ["calibrate", "environment", "geometry", "reflectance", "albedo", "finalize"]


def stages_for(kind: str) -> list[str]:
    if kind == "standin":
        return list(STANDIN_STREAMS)
    from appfusion.appfusion_addon.batch import available_stages

    return available_stages(ALL_STAGES)[0]


def settings_for(kind: str, work) -> Settings:
    """Small settings, so that a real run over the short recording takes seconds."""
    return Settings(n_points=2000, n_clusters=3, texture_size=256,
                    options={"finalize": {"output_dir": str(Path(work) / "asset")}})


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    from appfusion.core.simulate.session import simulate_recording

    return simulate_recording("three-materials", tmp_path_factory.mktemp("sim") / "s.afrec", seed=3, frames=24)


PATH_FIELDS = ("output_dir", "files")   # where a run wrote its asset: differs between the runs compared


def _results_equal(a: dict, b: dict, stages) -> None:
    for s in stages:
        ra, rb = a.get(s), b.get(s)
        assert (ra is None) == (rb is None), s
        if ra is None:
            continue
        for name in ra.__dataclass_fields__:
            if name in PATH_FIELDS:
                continue
            va, vb = getattr(ra, name), getattr(rb, name)
            if isinstance(va, np.ndarray) and va.dtype.kind in "fc":
                np.testing.assert_allclose(va, vb, rtol=1e-6, atol=1e-9, err_msg=f"{s}.{name}")
            elif isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb, err_msg=f"{s}.{name}")
            elif isinstance(va, float):
                assert va == pytest.approx(vb, rel=1e-6), f"{s}.{name}"
            else:
                assert va == vb, f"{s}.{name}"


def kill_and_resume(rec: Path, work: Path, kind: str, delays: list[float], implementations) -> Session:
    """Kill a child Session run at each delay in turn (each resuming the last), then finish in-process."""
    kills = 0
    for d in delays:
        lines = _kill_after([sys.executable, "-c", STAGE_CHILD, str(rec), str(work), str(HERE), kind], d,
                            timeout_s=600, must_kill=False)
        if "finished" in lines:     # the kill came after the end
            break
        kills += 1
    assert kills > 0, "every kill came after the run had finished: nothing was tested"
    sess = Session.resume(RecordingSource(rec), work, implementations)
    for _ in sess.run(stages_for(kind)):
        pass
    return sess


def test_kill_during_standin_stages_then_resume(tmp_path, small_recording):
    ref = Session(RecordingSource(small_recording), implementations=STANDINS)
    t0 = time.perf_counter()
    for _ in ref.run(stages_for("standin")):
        pass
    run_s = time.perf_counter() - t0
    rng = np.random.default_rng(int(os.environ.get("APPFUSION_KILL_SEED", time.time_ns() % 2**31)))
    # Kill points spread over the stand-in stages, scaled to what the same run took here
    # (each child resumes the last, so later points land in later stages).
    delays = [float(x) * run_s for x in rng.uniform(0.0, 0.66, POINTS)]
    sess = kill_and_resume(small_recording, tmp_path / "work", "standin", delays, STANDINS)
    assert sess.done == stages_for("standin")
    _results_equal(ref.results, sess.results, stages_for("standin"))


def test_crash_between_checkpoint_files_resumes_correctly(tmp_path, small_recording, monkeypatch):
    import appfusion.core.session as session_mod

    ref = Session(RecordingSource(small_recording), implementations=STANDINS)
    for _ in ref.run(["geometry"]):
        pass
    real_replace, calls = os.replace, {"n": 0}

    class Killed(BaseException):
        pass

    def replace(a, b):
        calls["n"] += 1
        real_replace(a, b)
        if calls["n"] == 5 and str(b).endswith(".npz"):    # third checkpoint: npz in place, json not yet
            raise Killed()
    monkeypatch.setattr(session_mod.os, "replace", replace)
    sess = Session(RecordingSource(small_recording), workdir=tmp_path / "w", implementations=STANDINS)
    sess.save()
    with pytest.raises(Killed):
        for _ in sess.run(["geometry"]):
            pass
    monkeypatch.setattr(session_mod.os, "replace", real_replace)
    again = Session.resume(RecordingSource(small_recording), tmp_path / "w", STANDINS)
    for _ in again.run(["geometry"]):
        pass
    _results_equal(ref.results, again.results, ["geometry"])


def _real_stages_missing() -> str | None:
    from appfusion.appfusion_addon.batch import available_stages

    _, missing = available_stages(ALL_STAGES)
    core = {s: why for s, why in missing.items() if s in ("geometry", "reflectance", "albedo", "finalize")}
    return ", ".join(f"{s} ({why})" for s, why in core.items()) or None


@pytest.mark.slow
def test_kill_during_real_stages_then_resume(tmp_path, small_recording):
    why = _real_stages_missing()
    if why:
        pytest.skip(f"real stages not there yet: {why}")
    stages = stages_for("real")
    ref = Session(RecordingSource(small_recording), settings_for("real", tmp_path / "ref"))
    t0 = time.perf_counter()
    for _ in ref.run(stages):
        pass
    run_s = time.perf_counter() - t0
    rng = np.random.default_rng(int(os.environ.get("APPFUSION_KILL_SEED", time.time_ns() % 2**31)))
    # Kill points inside the run whatever the machine's speed: the child's imports (~3 s),
    # then a random point in the first two thirds of what the same run took here.
    delays = [3.0 + float(x) * run_s for x in rng.uniform(0.1, 0.66, min(POINTS, 2))]
    sess = kill_and_resume(small_recording, tmp_path / "work", "real", delays, None)
    assert sess.done == stages
    _results_equal(ref.results, sess.results, stages)
