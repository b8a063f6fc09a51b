"""fakenect directories (INDEX.txt layout) import exactly; malformed ones are refused by name.
No public fakenect recording was found, so the test writes one from the real Kinect frames."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from appfusion.core.kinect.decode import bayer_from_bytes, demosaic_grbg, unpack_depth11
from appfusion.core.recording.import_fakenect import read_depth_pgm
from appfusion.core.recording.importer import detect_format, import_source
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording


def write_fakenect(d, depth, rgb, big_endian=False, device_json=True):
    d.mkdir()
    names = []
    for k in range(3):
        wall, ts = 1294886362.0 + k / 30, 3118787619 + 2_000_000 * k
        n = f"a-{wall - 0.001:.6f}-{ts}.dump"
        (d / n).write_bytes(struct.pack("<hhhbBI", 0, 819 - k, 10, -4, 0, 0))
        names.append(n)
        n = f"d-{wall:.6f}-{ts}.pgm"
        (d / n).write_bytes(b"P5 640 480 65535\n" + (depth + k).astype(">u2" if big_endian else "<u2").tobytes())
        names.append(n)
        n = f"r-{wall + 0.004:.6f}-{ts + 1000}.ppm"
        (d / n).write_bytes(b"P6 640 480 255\n" + rgb.tobytes())
        names.append(n)
    (d / "INDEX.txt").write_text("\n".join(names) + "\n")
    if device_json:
        reg = {k: 0 for k in ("ax", "bx", "cx", "dx", "ay", "by", "cy", "dy", "dx_start", "dy_start")}
        reg["pad_info"] = {"start_lines": 0, "end_lines": 0, "cropping_lines": 0}
        reg["zero_plane_info"] = {"dcmos_emitter_dist": 7.5, "dcmos_rcmos_dist": 2.4,
                                  "reference_distance": 120.0, "reference_pixel_size": 0.1042}
        (d / "device.json").write_text(json.dumps({"reg_info": reg, "const_shift": 200}))


@pytest.fixture
def real(real_raw_dir):
    depth = np.minimum(unpack_depth11((real_raw_dir / "depth.11bit.raw").read_bytes()), 2044)
    rgb = demosaic_grbg(bayer_from_bytes((real_raw_dir / "bayer.raw").read_bytes()))
    return depth, rgb


@pytest.mark.parametrize("big_endian", [False, True])
def test_fakenect_import_exact(tmp_path, real, big_endian):
    depth, rgb = real
    write_fakenect(tmp_path / "fk", depth, rgb, big_endian)
    assert detect_format(tmp_path / "fk") == "fakenect"
    out = import_source(tmp_path / "fk", tmp_path / "fk.afrec")
    assert validate_recording(out) == []
    rec = RecordingSource(out)
    frames = list(rec.frames())
    assert [f.stream for f in frames] == ["depth", "rgb"] * 3
    for k in range(3):
        d, r = frames[2 * k], frames[2 * k + 1]
        assert np.array_equal(d.data, depth + k) and np.array_equal(r.data, rgb)
        assert d.t == pytest.approx(0.001 + k / 30, abs=1e-5) and d.extra["device_ts"] == 3118787619 + 2_000_000 * k
        assert d.extra["accel_m_s2"][1] == pytest.approx((819 - k) / 819 * 9.80665, abs=1e-3)
    m = rec.meta
    assert m["depth"]["encoding"] == "kinect-disparity-11"
    assert m["depth"]["disparity_to_depth"]["a"] == pytest.approx(-25 * 0.1042 / (120 * 7.5))
    assert m["depth"]["K"][0][0] == pytest.approx(120 / (2 * 0.1042))


def test_without_device_json_uses_defaults(tmp_path, real):
    write_fakenect(tmp_path / "fk", *real, device_json=False)
    rec = RecordingSource(import_source(tmp_path / "fk", tmp_path / "o.afrec"))
    assert rec.meta["import"]["registration"] == "defaults" and len(rec) == 6


def test_malformed_index_names_file_and_line(tmp_path, real):
    write_fakenect(tmp_path / "fk", *real)
    idx = tmp_path / "fk" / "INDEX.txt"
    idx.write_text(idx.read_text() + "x-garbage.pgm\n")
    with pytest.raises(ValueError, match=r"INDEX.txt line 10: 'x-garbage.pgm'"):
        import_source(tmp_path / "fk", tmp_path / "o.afrec")


@settings(max_examples=80, deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_pgm_reader(tmp_path_factory, junk):
    p = tmp_path_factory.mktemp("pgm") / "d.pgm"
    p.write_bytes(junk if junk[:2] != b"P5" else b"P5 2 2 65535\n" + junk)
    try:
        img = read_depth_pgm(p)
    except ValueError:
        return
    assert img.dtype == np.uint16 and img.max() <= 2047


def test_device_json_whose_registration_is_not_finite_is_refused_by_name(tmp_path):
    # A const_shift of 1e308 (the importers' fuzz test found 1.7e307) makes the disparity model's b inf.
    d = tmp_path / "fk"
    write_fakenect(d, np.zeros((480, 640), np.uint16), np.zeros((480, 640, 3), np.uint8))
    dev = json.loads((d / "device.json").read_text())
    dev["const_shift"] = 1e308
    (d / "device.json").write_text(json.dumps(dev))
    with pytest.raises(ValueError, match="device.json"):
        import_source(d, tmp_path / "fk.afrec")
    assert not (tmp_path / "fk.afrec").exists()
