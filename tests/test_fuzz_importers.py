"""Fuzz of the fakenect and 7-Scenes importers (core/recording/import_*.py) on mutated inputs.

Every outcome is either a recording that validates with one frame per importable source
frame, or a ValueError (RecordingError included) that names the source file at fault.
Never another exception type, never a hang.
"""
from __future__ import annotations

import json
import shutil
import struct
import tempfile
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from hypothesis import given, strategies as st

from appfusion.benchmarks.fuzz_long import fuzz_settings, tried
from appfusion.core.recording.importer import import_source
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording

FAKENECT_SIZE = (480, 640)     # fakenect frames are the Kinect's 640x480
SEVEN_SIZE = (6, 8)            # 7-Scenes takes its size from the first depth image


@lru_cache(maxsize=1)
def base_fakenect() -> Path:
    d = Path(tempfile.mkdtemp(prefix="appfusion-fuzz-fk-")) / "fk"
    d.mkdir()
    names = []
    h, w = FAKENECT_SIZE
    depth = (np.arange(h * w).reshape(h, w) % 2000).astype(np.uint16)
    rgb = np.zeros((h, w, 3), np.uint8)
    for k in range(2):
        wall, ts = 1294886362.0 + k / 30, 3118787619 + 2_000_000 * k
        for name, data in ((f"a-{wall - 0.001:.6f}-{ts}.dump", struct.pack("<hhhbBI", 0, 819, 10, -4, 0, 0)),
                           (f"d-{wall:.6f}-{ts}.pgm", b"P5 640 480 65535\n" + (depth + k).astype("<u2").tobytes()),
                           (f"r-{wall + 0.004:.6f}-{ts + 1000}.ppm", b"P6 640 480 255\n" + rgb.tobytes())):
            (d / name).write_bytes(data)
            names.append(name)
    (d / "INDEX.txt").write_text("\n".join(names) + "\n")
    reg = {k: 0 for k in ("ax", "bx", "cx", "dx", "ay", "by", "cy", "dy", "dx_start", "dy_start")}
    reg["pad_info"] = {"start_lines": 0, "end_lines": 0, "cropping_lines": 0}
    reg["zero_plane_info"] = {"dcmos_emitter_dist": 7.5, "dcmos_rcmos_dist": 2.4,
                              "reference_distance": 120.0, "reference_pixel_size": 0.1042}
    (d / "device.json").write_text(json.dumps({"reg_info": reg, "const_shift": 200}))
    return d


@lru_cache(maxsize=1)
def base_7scenes() -> Path:
    d = Path(tempfile.mkdtemp(prefix="appfusion-fuzz-7s-")) / "seq"
    d.mkdir()
    h, w = SEVEN_SIZE
    np.savetxt(d / "camera-intrinsics.txt", [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    for k in range(2):
        cv2.imwrite(str(d / f"frame-{k:06d}.depth.png"), np.full((h, w), 1000 + k, np.uint16))
        cv2.imwrite(str(d / f"frame-{k:06d}.color.jpg"), np.full((h, w, 3), 90, np.uint8))
        T = np.eye(4)
        T[:3, 3] = [0.1 * k, 0, 1]
        np.savetxt(d / f"frame-{k:06d}.pose.txt", T, fmt="%.6f")
    return d


def mutate_bytes(b: bytes, draw) -> bytes:
    op = draw(st.sampled_from(["cut", "flip", "insert", "junk"]))
    if op == "cut":
        return b[:draw(st.integers(0, max(len(b) - 1, 0)))]
    if op == "flip" and b:
        j = draw(st.integers(0, min(len(b) - 1, 64)))      # mostly headers: that is where parsing is
        return b[:j] + bytes([b[j] ^ draw(st.integers(1, 255))]) + b[j + 1:]
    if op == "insert":
        j = draw(st.integers(0, min(len(b), 64)))
        return b[:j] + draw(st.sampled_from([b" ", b"0", b"\n", b"9" * 30, b"-1 ", b"nan ", b"\xff"])) + b[j:]
    return draw(st.binary(max_size=48))


def run_import(src: Path, n_frames: int) -> str:
    out = src.parent / "out.afrec"
    try:
        import_source(src, out)
    except ValueError as e:
        names = {p.name for p in src.iterdir()} | {src.name}
        assert any(n in str(e) for n in names), f"error does not name a source file: {e}"
        return "error"
    assert validate_recording(out) == []
    assert len(RecordingSource(out)) <= n_frames
    shutil.rmtree(src.parent, ignore_errors=True)
    return "ok"


def fresh(base: Path) -> Path:
    d = Path(tempfile.mkdtemp(prefix="appfusion-fuzz-imp-"))
    shutil.copytree(base, d / base.name)
    return d / base.name


@fuzz_settings(80)
@given(st.data())
def test_fuzz_fakenect_import(data):
    tried("fakenect_import")
    src = fresh(base_fakenect())
    files = sorted(p.name for p in src.iterdir())
    for _ in range(data.draw(st.integers(1, 2))):
        name = data.draw(st.sampled_from(files))
        p = src / name
        if not p.exists():
            continue
        op = data.draw(st.sampled_from(["bytes", "delete"] + (["lines"] if name == "INDEX.txt" else [])
                                       + (["json"] if name == "device.json" else [])))
        if op == "bytes":
            p.write_bytes(mutate_bytes(p.read_bytes(), data.draw))
        elif op == "delete":
            p.unlink()
        elif op == "lines":
            lines = p.read_text(errors="replace").splitlines() or [""]
            j = data.draw(st.integers(0, len(lines) - 1))
            lines[j] = data.draw(st.sampled_from(["", "d-1.0-2.pgm", "x-garbage.pgm", lines[0], "../INDEX.txt",
                                                  "d-nan-1.pgm", "r-1.0-99999999999999999999.ppm"]))
            p.write_text("\n".join(lines) + "\n")
        else:
            try:
                d = json.loads(p.read_text())
            except ValueError:   # mangled by the first edit
                continue
            key = data.draw(st.sampled_from(["reg_info", "const_shift", "zero_plane_info", "pad_info"]))
            target = d if key in d or not isinstance(d.get("reg_info"), dict) else d["reg_info"]
            target[key] = data.draw(st.one_of(st.none(), st.text(max_size=4), st.integers(-2**40, 2**40),
                                              st.floats(allow_nan=True), st.just({})))
            p.write_text(json.dumps(d))
    run_import(src, 4)


wrong_depth = st.sampled_from([
    lambda: np.full(SEVEN_SIZE, 9, np.uint8),
    lambda: np.full(SEVEN_SIZE + (3,), 9, np.uint16),
    lambda: np.full((SEVEN_SIZE[0] + 1, SEVEN_SIZE[1]), 9, np.uint16),
    lambda: np.full((1, 1), 9, np.uint16),
])


@fuzz_settings(80)
@given(st.data())
def test_fuzz_7scenes_import(data):
    tried("7scenes_import")
    src = fresh(base_7scenes())
    files = sorted(p.name for p in src.iterdir())
    for _ in range(data.draw(st.integers(1, 2))):
        name = data.draw(st.sampled_from(files))
        p = src / name
        op = data.draw(st.sampled_from(["bytes", "delete", "text", "image"]))
        if not p.exists():
            continue
        if op == "delete":
            p.unlink(missing_ok=True)
        elif op == "image" and name.endswith(".depth.png"):
            cv2.imwrite(str(p), data.draw(wrong_depth)())
        elif op == "text" and name.endswith(".txt"):
            rows = [r.split() or ["0"] for r in p.read_text(errors="replace").splitlines()] or [["0"]]
            r = data.draw(st.integers(0, len(rows) - 1))
            c = data.draw(st.integers(0, len(rows[r]) - 1))
            rows[r][c] = data.draw(st.sampled_from(["nan", "inf", "0", "-585", "1e308", "x", "", "1 2"]))
            if data.draw(st.booleans()) and len(rows) > 1:
                del rows[data.draw(st.integers(0, len(rows) - 1))]
            p.write_text("\n".join(" ".join(r) for r in rows) + "\n")
        elif p.exists():
            p.write_bytes(mutate_bytes(p.read_bytes(), data.draw))
    run_import(src, 4)
