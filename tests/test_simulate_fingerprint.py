"""The cache check of simulated recordings: which sources the simulator runs, and when a
recording is simulated again."""
from __future__ import annotations

import hashlib
from pathlib import Path

from appfusion.core.simulate import fingerprint as fp


def test_digest_of_names_and_bytes_in_sorted_order(tmp_path):
    (tmp_path / "b.py").write_bytes(b"two")
    (tmp_path / "a.py").write_bytes(b"one")
    want = hashlib.sha256(b"a.py\0one\0" + b"b.py\0two\0").hexdigest()
    assert fp.digest(tmp_path, [tmp_path / "b.py", tmp_path / "a.py"]) == want
    (tmp_path / "b.py").write_bytes(b"twO")
    assert fp.digest(tmp_path, [tmp_path / "a.py", tmp_path / "b.py"]) != want


def test_simulator_sources_are_what_the_simulator_imports():
    names = {str(p.relative_to(fp.CORE)) for p in fp.simulator_sources()}
    # its own modules and the shared ones it renders with
    assert {"simulate/session.py", "simulate/presets.py", "simulate/sensor_ir.py", "calib/depth.py",
            "recording/writer.py", "kinect/decode.py"} <= names
    # not the stages that scan what it recorded
    assert not names & {"brdf/fit.py", "appearance/stage.py", "geometry/tracking.py", "simulate/fingerprint.py"}


def test_a_cached_recording_is_reused_only_when_count_and_simulator_match(tmp_path):
    rec = tmp_path / "three-materials-s0-full.afrec"
    assert "not recorded yet" in fp.stale_reason(rec, None, 1120)
    assert "has 880 frames and the simulator now plans 1120" in fp.stale_reason(rec, 880, 1120)
    assert "another version of the simulator" in fp.stale_reason(rec, 1120, 1120)    # no digest kept
    mark = tmp_path / "three-materials-s0-full.afrec.simulator"
    mark.write_text("0" * 64 + "\n")
    assert "another version of the simulator" in fp.stale_reason(rec, 1120, 1120)
    mark.write_text(fp.simulator_digest() + "\n")
    assert fp.stale_reason(rec, 1120, 1120) is None
    assert Path(mark).read_text().strip() == fp.digest(fp.CORE.parent, fp.simulator_sources())


def test_cached_recording_simulates_only_when_stale(tmp_path):
    rec, why = tmp_path / "three-materials-s0-10.afrec", []
    assert fp.cached_recording(rec, "three-materials", 0, 10, log=why.append) == rec
    assert why == ["three-materials-s0-10.afrec is not recorded yet"]
    first = (rec / "frames.jsonl").stat().st_mtime_ns
    fp.cached_recording(rec, "three-materials", 0, 10, log=why.append)      # current: reused
    assert len(why) == 1 and (rec / "frames.jsonl").stat().st_mtime_ns == first
    (tmp_path / "three-materials-s0-10.afrec.simulator").write_text("an older simulator\n")
    fp.cached_recording(rec, "three-materials", 0, 10, log=why.append)
    assert why[1:] == ["three-materials-s0-10.afrec was made by another version of the simulator"]
    assert fp.stale_reason(rec, 10, 10) is None


def test_cached_recording_forced_and_with_progress(tmp_path):
    rec, why, seen = tmp_path / "three-materials-s0-10.afrec", [], []
    fp.cached_recording(rec, "three-materials", 0, 10, log=why.append)
    fp.cached_recording(rec, "three-materials", 0, 10, log=why.append, force=True,
                        progress=lambda done, total: seen.append((done, total)))
    assert why[1] == "three-materials-s0-10.afrec: simulated again, as asked"
    assert seen and seen[-1][0] == seen[-1][1] and fp.stale_reason(rec, 10, 10) is None
