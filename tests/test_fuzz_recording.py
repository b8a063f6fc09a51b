"""Fuzz of the recording reader and validator: mutated recording.json, frames.jsonl lines,
frame PNGs and ground-truth files.

Every outcome must be one of: the recording opens and every listed frame reads back, or a
:class:`RecordingError` whose ``file`` names the offending file (and, for frames.jsonl, the
line). Never another exception type, never a hang. The reader and the validator must agree:
``validate_recording`` finds no problem exactly when the reader reads every frame.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, strategies as st

from appfusion.benchmarks.fuzz_long import fuzz_settings, tried
from appfusion.core.recording.errors import RecordingError
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording
from appfusion.core.recording.writer import RecordingWriter, default_meta

W, H = 8, 6


@lru_cache(maxsize=1)
def base_recording() -> Path:
    """A tiny valid recording (8x6 images, every stream, ground truth) to mutate copies of."""
    root = Path(tempfile.mkdtemp(prefix="appfusion-fuzz-rec-"))
    meta = default_meta()
    for s in ("depth", "ir", "rgb"):
        meta[s].update(width=W, height=H)
    rng = np.random.default_rng(0)
    with RecordingWriter(root / "base.afrec", meta) as w:
        for k in range(3):
            t = k / 30
            w.write_frame("depth", "geometry", t, rng.integers(0, 2048, (H, W)).astype(np.uint16), device_ts=k)
            w.write_frame("ir", "geometry", t, rng.integers(0, 1024, (H, W)).astype(np.uint16), exposure=1.0)
            w.write_frame("rgb", "albedo", t + 0.01, rng.integers(0, 256, (H, W)).astype(np.uint8))
        for i in range(9):
            w.write_pose(i, np.eye(4))
        w.write_groundtruth(
            object={"vertices": rng.normal(size=(4, 3)), "faces": np.array([[0, 1, 2], [0, 2, 3]]),
                    "rho_d": np.full((4, 3), 0.5), "rho_s": np.full((4, 3), 0.1), "alpha": np.full(4, 0.2),
                    "cluster": np.zeros(4, np.int32)},
            materials=[{"model": "ward", "alpha": 0.2, "rho_s": [0.1] * 3}],
            environment=np.ones((4, 8, 3)), ball={"center_board_m": [0, 0, 0.05], "radius_m": 0.05})
    return root / "base.afrec"


def fresh_copy() -> Path:
    d = Path(tempfile.mkdtemp(prefix="appfusion-fuzz-"))
    shutil.copytree(base_recording(), d / "r.afrec")
    return d / "r.afrec"


def read_everything(rec: Path, groundtruth: bool = False) -> str:
    """Open, read every frame, validate; assert the outcome is clean. Returns 'ok' or 'error'."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            src = RecordingSource(rec)
            frames = list(src.frames())
            if groundtruth and src.groundtruth is not None:
                gt = src.groundtruth
                _ = (gt.poses, gt.object, gt.materials, gt.environment, gt.ball)
        outcome = "ok"
    except RecordingError as e:
        assert e.file, f"RecordingError without a file: {e}"
        assert str(rec) in e.file or Path(e.file).name in ("recording.json", "frames.jsonl"), e.file
        if Path(e.file).name == "frames.jsonl" and "missing" not in e.message:
            assert e.line is not None, f"frames.jsonl error without a line: {e}"
        outcome = "error"
    problems = validate_recording(rec, groundtruth=groundtruth)
    assert all(isinstance(p, str) and p for p in problems)
    if not groundtruth:
        # reader and validator agree on the same recording
        assert (outcome == "ok") == (problems == []), (outcome, problems)
        if outcome == "ok":
            for f in frames:
                assert f.data.shape[:2] == (src.meta[f.stream]["height"], src.meta[f.stream]["width"])
    shutil.rmtree(rec.parent, ignore_errors=True)
    return outcome


# ------------------------------------------------------------------ JSON mutations

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.sampled_from([10**400, -10**400]),
                      st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                      st.sampled_from(["geometry", "depth", "rgb", "kinect-disparity-11", "bayer-grbg", "rgb/x.png"]))
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                          max_leaves=6)


def mutate_json(data, draw, depth: int = 0):
    """One random edit somewhere in a JSON tree: delete, replace, or wrap a node."""
    children = list(data.keys()) if isinstance(data, dict) else list(range(len(data))) if isinstance(data, list) else []
    if children and (depth == 0 or draw(st.booleans())):
        k = draw(st.sampled_from(children))
        op = draw(st.sampled_from(["descend", "delete", "replace"]))
        if op == "descend" and isinstance(data[k], (dict, list)) and data[k]:
            data[k] = mutate_json(data[k], draw, depth + 1)
        elif op == "delete":
            del data[k]
        else:
            data[k] = draw(json_value)
        return data
    return draw(st.one_of(json_value, st.just([data]), st.just({"x": data})))


def mutate_bytes(b: bytes, draw) -> bytes:
    op = draw(st.sampled_from(["cut", "flip", "insert", "junk"]))
    if op == "cut":
        return b[:draw(st.integers(0, max(len(b) - 1, 0)))]
    if op == "flip" and b:
        j = draw(st.integers(0, len(b) - 1))
        return b[:j] + bytes([b[j] ^ draw(st.integers(1, 255))]) + b[j + 1:]
    if op == "insert":
        j = draw(st.integers(0, len(b)))
        return b[:j] + draw(st.sampled_from([b"\x00", b"\xff\xfe", b"{", b"}", b"\n", b'"', b"9" * 5000, b"NaN"])) + b[j:]
    return draw(st.binary(max_size=64))


@fuzz_settings(150)
@given(st.data())
def test_fuzz_recording_json(data):
    tried("recording_json")
    rec = fresh_copy()
    p = rec / "recording.json"
    if data.draw(st.booleans()):
        meta = json.loads(p.read_text())
        for _ in range(data.draw(st.integers(1, 3))):
            meta = mutate_json(meta, data.draw)
        p.write_text(json.dumps(meta))
    else:
        p.write_bytes(mutate_bytes(p.read_bytes(), data.draw))
    read_everything(rec)


@fuzz_settings(150)
@given(st.data())
def test_fuzz_frames_jsonl(data):
    tried("frames_jsonl")
    rec = fresh_copy()
    p = rec / "frames.jsonl"
    lines = p.read_text().split("\n")[:-1]
    for _ in range(data.draw(st.integers(1, 3))):
        if not lines:
            break
        j = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["json", "bytes", "delete", "duplicate", "swap", "blank", "type"]))
        try:
            obj = json.loads(lines[j])
        except ValueError:       # already mangled by an earlier edit
            obj, op = None, "delete"
        if op == "json":
            lines[j] = json.dumps(mutate_json(obj, data.draw))
        elif op == "bytes":
            lines[j] = mutate_bytes(lines[j].encode(), data.draw).decode("utf-8", "replace").replace("\n", " ")
        elif op == "delete":
            del lines[j]
        elif op == "duplicate":
            lines.insert(j, lines[j])
        elif op == "swap" and j + 1 < len(lines):
            lines[j], lines[j + 1] = lines[j + 1], lines[j]
        elif op == "blank":
            lines.insert(j, "")
        elif isinstance(obj, dict):   # a known field with a value of the wrong type
            obj[data.draw(st.sampled_from(["i", "t", "phase", "stream", "file", "device_ts", "dropped_packets",
                                           "exposure"]))] = data.draw(json_leaf)
            lines[j] = json.dumps(obj)
    text = "\n".join(lines) + ("\n" if data.draw(st.booleans()) else "")   # no final newline: cut-off case
    p.write_text(text)
    read_everything(rec)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


wrong_images = st.sampled_from([
    ("u8 gray", lambda: np.zeros((H, W), np.uint8)),
    ("u16 rgb", lambda: np.zeros((H, W, 3), np.uint16)),
    ("u8 rgba", lambda: np.zeros((H, W, 4), np.uint8)),
    ("u8 rgb", lambda: np.zeros((H, W, 3), np.uint8)),
    ("u16 big", lambda: np.full((H, W), 65535, np.uint16)),
    ("u16 wrong shape", lambda: np.zeros((H + 1, W), np.uint16)),
    ("u8 wrong shape", lambda: np.zeros((H, W - 1), np.uint8)),
    ("1x1", lambda: np.zeros((1, 1), np.uint16)),
])


@fuzz_settings(120)
@given(st.data(), st.integers(0, 8))
def test_fuzz_frame_pngs(data, i):
    tried("frame_png")
    rec = fresh_copy()
    entry = json.loads((rec / "frames.jsonl").read_text().split("\n")[i])
    p = rec / entry["file"]
    op = data.draw(st.sampled_from(["bytes", "image", "missing", "directory", "empty"]))
    if op == "bytes":
        p.write_bytes(mutate_bytes(p.read_bytes(), data.draw))
    elif op == "image":
        p.write_bytes(_png(data.draw(wrong_images)[1]()))
    elif op == "missing":
        p.unlink()
    elif op == "directory":
        p.unlink()
        p.mkdir()
    else:
        p.write_bytes(b"")
    read_everything(rec)


@fuzz_settings(100)
@given(st.data(), st.sampled_from(["poses.jsonl", "materials.json", "ball.json", "object.npz", "environment.exr"]))
def test_fuzz_groundtruth_files(data, name):
    """The validator (--groundtruth) reports broken ground truth by file; the reader's lazy
    accessors raise RecordingError/ValueError, never a bare KeyError or TypeError."""
    tried("groundtruth")
    rec = fresh_copy()
    p = rec / "groundtruth" / name
    if name.endswith((".json", ".jsonl")) and data.draw(st.booleans()):
        if name.endswith(".jsonl"):
            lines = p.read_text().split("\n")[:-1]
            j = data.draw(st.integers(0, len(lines) - 1))
            lines[j] = json.dumps(mutate_json(json.loads(lines[j]), data.draw))
            p.write_text("\n".join(lines) + "\n")
        else:
            p.write_text(json.dumps(mutate_json(json.loads(p.read_text()), data.draw)))
    else:
        p.write_bytes(mutate_bytes(p.read_bytes(), data.draw))
    problems = validate_recording(rec, groundtruth=True)
    assert all(isinstance(q, str) for q in problems)
    src = RecordingSource(rec)
    gt = src.groundtruth
    try:
        _ = (gt.poses, gt.object, gt.materials, gt.environment, gt.ball)
    except ValueError as e:   # RecordingError is a ValueError
        assert name in str(e), str(e)
    shutil.rmtree(rec.parent, ignore_errors=True)


def _patched_zip_members(data: bytes, flags: int = 0, method: int | None = None) -> bytes:
    """A zip with every member's central-directory header given extra flag bits and, if
    given, another compression method (the local headers stay: zipfile trusts the directory)."""
    b = bytearray(data)
    at = b.find(b"PK\x01\x02")
    while at >= 0:
        b[at + 8:at + 10] = (int.from_bytes(b[at + 8:at + 10], "little") | flags).to_bytes(2, "little")
        if method is not None:
            b[at + 10:at + 12] = method.to_bytes(2, "little")
        at = b.find(b"PK\x01\x02", at + 4)
    return bytes(b)


def test_groundtruth_npz_with_unreadable_members_is_reported_by_file():
    # What the fuzz test once drew: members marked encrypted (RuntimeError from zipfile),
    # strongly encrypted or patched (NotImplementedError), or in an unknown or mismatched method.
    for flags, method in ((0x1, None), (0x40, None), (0x20, None), (0, 99), (0, 14)):
        rec = fresh_copy()
        p = rec / "groundtruth" / "object.npz"
        p.write_bytes(_patched_zip_members(p.read_bytes(), flags, method))
        problems = validate_recording(rec, groundtruth=True)
        assert any("object.npz" in q and "not a readable npz" in q for q in problems), (flags, method, problems)
        with pytest.raises(RecordingError, match="object.npz"):
            _ = RecordingSource(rec).groundtruth.object
        shutil.rmtree(rec.parent, ignore_errors=True)
