"""Import a libfreenect ``fakenect-record`` directory as a v1 recording (protocol doc section 7).

``INDEX.txt`` lists files in arrival order, named ``<type>-<walltime>-<timestamp>.<ext>``:
``d`` depth PGM (``P5 640 480 65535`` then host-order, i.e. little-endian, u16 raw 11-bit
disparity), ``r`` RGB PPM (``P6 640 480 255``, demosaiced RGB24), ``a`` accelerometer dump
(int16 x, y, z counts, int8 tilt in half degrees, pad, u32 status). ``device.json``, when
present, carries the registration data (used for K and the disparity model). ``t`` is the
wall time since the first entry; the device timestamp and the latest accelerometer reading
travel with each frame.
"""
from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .writer import RecordingWriter, default_meta

NAME_RE = re.compile(r"^([dra])-(\d+(?:\.\d+)?)-(\d+)\.(pgm|ppm|dump)$")
COUNTS_PER_G, G = 819.0, 9.80665


def is_fakenect(src: Path) -> bool:
    return Path(src, "INDEX.txt").is_file()


def read_pnm(p: Path, magic: bytes) -> tuple[int, int, int, memoryview]:
    """(width, height, maxval, pixel bytes) of a binary PGM/PPM."""
    data = p.read_bytes()
    m = re.match(rb"(P[56])\s+(\d+)\s+(\d+)\s+(\d+)\s", data)
    if not m or m.group(1) != magic:
        raise ValueError(f"{p}: not a binary {magic.decode()} file")
    w, h, maxval = (int(g) for g in m.groups()[1:])
    if not (w and h and maxval):
        raise ValueError(f"{p}: header says {w}x{h} pixels with maxval {maxval}")
    body = memoryview(data)[m.end():]
    need = w * h * (3 if magic == b"P6" else 1) * (2 if maxval > 255 else 1)
    if len(body) < need:
        raise ValueError(f"{p}: {len(body)} pixel bytes, {w}x{h} needs {need} (file cut off?)")
    return w, h, maxval, body[:need]


def read_depth_pgm(p: Path) -> np.ndarray:
    """(H, W) uint16 raw disparity. fakenect writes host order; a big-endian file (a
    standards-conforming PGM) is recognised by its values not fitting 11 bits."""
    w, h, maxval, body = read_pnm(p, b"P5")
    if maxval <= 255:
        raise ValueError(f"{p}: 8-bit PGM, expected 16-bit raw depth")
    le = np.frombuffer(body, "<u2").reshape(h, w)
    if le.max() <= 2047:
        return le.copy()
    be = np.frombuffer(body, ">u2").reshape(h, w)
    if be.max() <= 2047:
        return be.astype(np.uint16)
    raise ValueError(f"{p}: values exceed 11 bits in either byte order; not raw Kinect depth")


def read_accel(p: Path) -> list[float] | None:
    data = p.read_bytes()
    if len(data) != 12:
        return None     # older fakenect struct layouts: fakenect itself skips them too
    x, y, z = struct.unpack_from("<hhh", data)
    return [round(v / COUNTS_PER_G * G, 4) for v in (x, y, z)]


def registration_from_device_json(p: Path) -> dict | None:
    """device.json (fakenect >= 2017) -> registration_meta blocks, or None when absent."""
    from ..kinect.registration import registration_meta

    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text())
        reg = d["reg_info"]
        zp = reg["zero_plane_info"]
        pad = reg["pad_info"]
        zero_plane = {"dcmos_emitter_distance_cm": float(zp["dcmos_emitter_dist"]),
                      "dcmos_rcmos_distance_cm": float(zp["dcmos_rcmos_dist"]),
                      "reference_distance_mm": float(zp["reference_distance"]),
                      "reference_pixel_size_mm": float(zp["reference_pixel_size"])}
        regs = {k: int(v) for k, v in reg.items() if isinstance(v, (int, float))}
        pads = {k: int(pad[k]) for k in ("start_lines", "end_lines", "cropping_lines")}
        return registration_meta(regs, pads, zero_plane, int(d["const_shift"]))
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise ValueError(f"{p}: malformed fakenect device.json ({e!r})") from e


def import_fakenect(src: str | Path, out: str | Path, overwrite: bool = False, phase: str = "geometry") -> Path:
    src, out = Path(src), Path(out)
    entries = []
    try:
        index = (src / "INDEX.txt").read_text()
    except UnicodeDecodeError as e:
        raise ValueError(f"{src / 'INDEX.txt'}: not a text file ({e})") from e
    for n, line in enumerate(index.splitlines(), 1):
        name = line.strip()
        if not name:
            continue
        m = NAME_RE.match(name)
        if not m:
            raise ValueError(f"{src / 'INDEX.txt'} line {n}: {name!r} is not <d|r|a>-<walltime>-<timestamp>.<ext>")
        entries.append((n, m.group(1), float(m.group(2)), int(m.group(3)), src / name))
    if not any(e[1] in "dr" for e in entries):
        raise ValueError(f"{src / 'INDEX.txt'}: lists no depth or RGB frames")
    reg = registration_from_device_json(src / "device.json")
    kw = {}
    if reg is not None:
        d2d = reg["depth"]["disparity_to_depth"]
        kw = dict(disparity_a=d2d["a"], disparity_b=d2d["b"], depth_K=reg["depth"]["K"], ir_K=reg["ir"]["K"],
                  rgb_K=reg["rgb"]["K"], T_depth_rgb=reg["rgb"]["T_depth_rgb"])
    try:
        meta = default_meta(device={"kind": "kinect-v1", "model": "unknown", "serial": "", "source": "fakenect"},
                            rgb_encoding="rgb", rgb_transfer="linear", phases=[{"name": phase}], **kw)
    except ValueError as e:
        # only device.json's numbers reach the metadata: e.g. a const_shift of 1e308 makes b inf
        raise ValueError(f"{src / 'device.json'}: its registration gives no valid recording ({e})") from e
    meta["import"] = {"format": "fakenect", "source": str(src), "registration": "device.json" if reg else "defaults"}
    if reg is not None:
        meta["kinect_registration"] = reg["kinect_registration"]
    t0 = next(e[2] for e in entries)
    last_t, accel = 0.0, None
    with RecordingWriter(out, meta, overwrite=overwrite) as wr:
        for n, kind, wall, ts, p in entries:
            if not p.is_file():
                raise ValueError(f"{src / 'INDEX.txt'} line {n}: {p.name} is missing")
            if kind == "a":
                accel = read_accel(p) or accel
                continue
            t = last_t = max(round(wall - t0, 6), last_t)
            extra = {"device_ts": ts}
            if accel is not None:
                extra["accel_m_s2"] = accel
            if kind == "d":
                stream, img = "depth", read_depth_pgm(p)
            else:
                w, h, maxval, body = read_pnm(p, b"P6")
                if maxval != 255:
                    raise ValueError(f"{p}: expected an 8-bit PPM, maxval is {maxval}")
                stream, img = "rgb", np.frombuffer(body, np.uint8).reshape(h, w, 3)
            try:
                wr.write_frame(stream, phase, t, img, **extra)
            except RecordingError as e:   # name the source file, not the frame being written
                raise ValueError(f"{p}: {e.message}") from e
    return out
