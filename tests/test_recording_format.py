"""Recording format v1: writer/reader round trip, strict validation with file and line."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from appfusion.core.frames import FrameSource
from appfusion.core.recording.errors import RecordingError
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording
from appfusion.core.recording.writer import RecordingWriter, default_meta

from conftest import shared_path


def _object(V=4):
    return {"vertices": np.random.default_rng(0).normal(size=(V, 3)), "faces": np.array([[0, 1, 2], [0, 2, 3]]),
            "rho_d": np.full((V, 3), 0.5), "rho_s": np.full((V, 3), 0.1), "alpha": np.full(V, 0.2),
            "cluster": np.zeros(V, np.int32)}


def _write(path, n=3, groundtruth=True):
    rng = np.random.default_rng(1)
    meta = default_meta(device={"kind": "kinect-v1", "model": "test", "serial": "x", "source": "test"})
    imgs = []
    with RecordingWriter(path, meta) as w:
        for k in range(n):
            t = k / 30
            d = rng.integers(0, 2048, (480, 640)).astype(np.uint16)
            ir = rng.integers(0, 1024, (488, 640)).astype(np.uint16)
            rgb = rng.integers(0, 256, (480, 640)).astype(np.uint8)
            for s, img, ph in (("depth", d, "reflectance"), ("ir", ir, "reflectance"), ("rgb", rgb, "albedo")):
                i = w.write_frame(s, ph, t, img, exposure=1.5)
                imgs.append((i, s, img))
                if groundtruth:
                    w.write_pose(i, np.eye(4))
        if groundtruth:
            w.write_groundtruth(object=_object(), materials=[{"model": "ward", "alpha": 0.2, "rho_s": [0.1] * 3}],
                                environment=np.ones((8, 16, 3)),
                                ball={"center_board_m": [0, 0, 0.05], "radius_m": 0.05})
    return imgs


def test_round_trip(tmp_path):
    rec = tmp_path / "a.afrec"
    imgs = _write(rec)
    src = RecordingSource(rec)
    assert isinstance(src, FrameSource)
    got = list(src.frames())
    assert [f.i for f in got] == [i for i, _, _ in imgs]
    for f, (i, s, img) in zip(got, imgs):
        assert f.stream == s and f.data.dtype == img.dtype and np.array_equal(f.data, img)
        assert f.extra == {"exposure": 1.5}
    assert [f.i for f in src.frames(phase="albedo")] == [2, 5, 8]
    assert [f.i for f in src.frames(streams=("ir",), start=4)] == [4, 7]
    gt = src.groundtruth
    assert gt.poses[5].shape == (4, 4) and gt.materials[0]["alpha"] == 0.2
    assert gt.object["faces"].shape == (2, 3) and gt.environment.shape == (8, 16, 3)
    assert gt.ball["radius_m"] == 0.05
    assert validate_recording(rec, groundtruth=True) == []


def test_rgb_three_channel_round_trip(tmp_path):
    meta = default_meta(rgb_encoding="rgb")
    img = np.zeros((480, 640, 3), np.uint8)
    img[..., 0] = 200  # red stays red through cv2's BGR files
    with RecordingWriter(tmp_path / "c", meta) as w:
        w.write_frame("rgb", "albedo", 0.0, img)
    (f,) = RecordingSource(tmp_path / "c").frames()
    assert f.data.shape == (480, 640, 3) and f.data[0, 0].tolist() == [200, 0, 0]


def test_reference_validator_accepts(tmp_path):
    script = shared_path("tools", "validate_recording.py")
    rec = tmp_path / "a.afrec"
    _write(rec)
    r = subprocess.run([sys.executable, str(script), str(rec), "--groundtruth"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_writer_refuses_bad_input(tmp_path):
    with RecordingWriter(tmp_path / "w", default_meta()) as w:
        with pytest.raises(RecordingError, match="size"):
            w.write_frame("depth", "geometry", 0.0, np.zeros((10, 10), np.uint16))
        with pytest.raises(RecordingError, match="exceeds 10 bits"):
            w.write_frame("ir", "geometry", 0.0, np.full((488, 640), 1024, np.uint16))
        with pytest.raises(ValueError, match="phase"):
            w.write_frame("depth", "nope", 0.0, np.zeros((480, 640), np.uint16))
    with pytest.raises(FileExistsError):
        RecordingWriter(tmp_path / "w", default_meta())
    RecordingWriter(tmp_path / "w", default_meta(), overwrite=True).close()


def _lines(rec):
    return (rec / "frames.jsonl").read_text().split("\n")


def _set_lines(rec, lines):
    (rec / "frames.jsonl").write_text("\n".join(lines))


@pytest.mark.parametrize("mutate, message", [
    (lambda f: f.update(i=0), "line 2: i = 0 is not greater"),
    (lambda f: f.update(stream="sonar"), "line 2: stream"),
    (lambda f: f.update(file="depth/x.png"), "line 2: file must be"),
    (lambda f: f.update(t=-1), "line 2: t must be"),
    (lambda f: f.update(phase="lunch"), "line 2: phase 'lunch'"),
    (lambda f: f.pop("i"), "line 2: i must be"),
])
def test_malformed_line_names_file_and_line(tmp_path, mutate, message):
    rec = tmp_path / "a.afrec"
    _write(rec, groundtruth=False)
    lines = _lines(rec)
    f = json.loads(lines[1])
    mutate(f)
    lines[1] = json.dumps(f)
    _set_lines(rec, lines)
    with pytest.raises(RecordingError, match="frames.jsonl " + message.replace("(", r"\(")) as e:
        RecordingSource(rec)
    assert e.value.line == 2
    assert any("frames.jsonl line 2" in p for p in validate_recording(rec))


def test_broken_json_line_is_an_error_but_cut_off_last_line_a_warning(tmp_path):
    rec = tmp_path / "a.afrec"
    _write(rec, groundtruth=False)
    lines = _lines(rec)
    good = list(lines)
    lines[3] = lines[3][:20]
    _set_lines(rec, lines)
    with pytest.raises(RecordingError, match=r"frames.jsonl line 4: malformed JSON"):
        RecordingSource(rec)
    # the crash case: the last line has no newline and is cut off
    _set_lines(rec, good[:-1][:-1] + [good[-2][:25]])
    with pytest.warns(UserWarning, match="cut-off last line"):
        src = RecordingSource(rec)
    assert len(src) == 8
    assert validate_recording(rec) == []


def test_meta_problems(tmp_path):
    rec = tmp_path / "a.afrec"
    _write(rec, n=1, groundtruth=False)
    meta = json.loads((rec / "recording.json").read_text())
    for change, message in [({"version": 2}, "version 2 is newer"),
                            ({"format": "x"}, "format"),
                            ({"depth": {**meta["depth"], "encoding": "mm"}}, "depth.encoding"),
                            ({"ir": {**meta["ir"], "K": [[1, 0]]}}, "ir.K"),
                            ({"rgb": {**meta["rgb"], "T_depth_rgb": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}},
                             "rgb.T_depth_rgb rotation")]:
        (rec / "recording.json").write_text(json.dumps({**meta, **change}))
        with pytest.raises(RecordingError, match="recording.json: " + message):
            RecordingSource(rec)
    (rec / "recording.json").write_text("{\n  \"format\": ,\n}")
    with pytest.raises(RecordingError, match="recording.json line 2"):
        RecordingSource(rec)


def test_image_and_groundtruth_problems(tmp_path):
    import cv2

    rec = tmp_path / "a.afrec"
    _write(rec, n=2)
    cv2.imwrite(str(rec / "ir/000000004.png"), np.zeros((488, 640), np.uint8))
    (rec / "depth/000000003.png").unlink()
    lines = (rec / "groundtruth/poses.jsonl").read_text().split("\n")
    (rec / "groundtruth/poses.jsonl").write_text("\n".join(lines[:2] + ['{"i": 2, "T_board_depth": [[1]]}'] + lines[3:]))
    probs = validate_recording(rec, groundtruth=True)
    assert any("ir/000000004.png: must be 16-bit" in p for p in probs)
    assert any("depth/000000003.png: frame 3 is listed but its file is missing" in p for p in probs)
    assert any("poses.jsonl line 3: T_board_depth" in p for p in probs)
    with pytest.raises(RecordingError, match="000000004.png"):
        list(RecordingSource(rec).frames(streams=("ir",)))
    z = _object()
    z["cluster"][:] = 3
    np.savez(rec / "groundtruth/object.npz", **z)
    assert any("object.npz: cluster must be integers indexing the 1" in p for p in validate_recording(rec, True))
