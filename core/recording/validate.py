"""Strict validator of the AppFusion recording format v1 (``shared/docs/recording-format.md``).

Every check returns :class:`RecordingError` objects that name the file and, for the
line-oriented files, the line; the reader raises the first one, :func:`validate_recording`
reports them all. Run as ``python -m appfusion.core.recording.validate REC [--groundtruth]``.
"""
from __future__ import annotations

import json
import lzma
import math
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..frames import STREAMS
from .errors import RecordingError

FORMAT = "appfusion-recording"
SUPPORTED_MAJOR = 1
DEPTH_ENCODINGS = ("kinect-disparity-11", "depth-mm")
RGB_ENCODINGS = ("bayer-grbg", "rgb")
TRANSFERS = ("linear", "srgb")
DISPARITY_MAX = 2047
GROUNDTRUTH_REQUIRED = ("poses.jsonl", "object.npz", "materials.json")
# What np.load raises on a damaged npz (zip members are read lazily, so also while indexing);
# a flipped bit in a member's header can name an unsupported method or flag (zipfile raises
# NotImplementedError), an encrypted member (RuntimeError) or LZMA data (LZMAError).
NPZ_ERRORS = (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError,
              RuntimeError, lzma.LZMAError)
OBJECT_KEYS = ("vertices", "faces", "rho_d", "rho_s", "alpha", "cluster")


def _num(x) -> bool:
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:     # a JSON integer too large for a float
        return False


def _int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _matrix(x, rows: int, cols: int) -> np.ndarray | None:
    """x as a (rows, cols) float array if it is a nested list of finite numbers, else None."""
    if not (isinstance(x, list) and len(x) == rows):
        return None
    if not all(isinstance(r, list) and len(r) == cols and all(_num(v) for v in r) for r in x):
        return None
    return np.asarray(x, np.float64)


def rigid_problem(T: np.ndarray) -> str | None:
    """Why a (4, 4) array is not a rigid transform, or None."""
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return "is not a finite 4x4 matrix"
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        return f"last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        return "rotation part is not a proper rotation"
    return None


def version_major(version) -> int | None:
    """The major version of ``recording.json``'s ``version`` field, None if malformed."""
    if _int(version):
        return version
    if isinstance(version, float) and math.isfinite(version) and version >= 1:
        return int(version)
    return None


def _check_K(block: dict, name: str, bad) -> None:
    K = _matrix(block.get("K"), 3, 3)
    if K is None:
        bad(f"{name}.K must be a 3x3 list of numbers, got {block.get('K')!r}")
    elif K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        bad(f"{name}.K is not a pinhole matrix with positive focal lengths: {K.tolist()}")


def _check_size(block: dict, name: str, bad) -> None:
    for key in ("width", "height"):
        v = block.get(key)
        if not (_int(v) and v > 0):
            bad(f"{name}.{key} must be a positive integer, got {v!r}")


def check_meta(meta, file: str = "recording.json") -> list[RecordingError]:
    """Every way ``meta`` (the parsed recording.json) breaks v1."""
    problems: list[RecordingError] = []

    def bad(msg):
        problems.append(RecordingError(msg, file))

    if not isinstance(meta, dict):
        bad(f"top level must be a JSON object, got {type(meta).__name__}")
        return problems
    if meta.get("format") != FORMAT:
        bad(f"format is {meta.get('format')!r}, expected {FORMAT!r}")
    major = version_major(meta.get("version"))
    if major is None:
        bad(f"version must be a number, got {meta.get('version')!r}")
        return problems
    if major > SUPPORTED_MAJOR:
        bad(f"version {meta.get('version')} is newer than this reader supports "
            f"(major {SUPPORTED_MAJOR}); update AppFusion to read it")
        return problems
    if major < 1:
        bad(f"version {meta.get('version')} is not a valid version (expected 1)")
    if "created" in meta and not isinstance(meta["created"], str):
        bad(f"created must be a string, got {meta['created']!r}")
    if "device" in meta and not isinstance(meta["device"], dict):
        bad("device must be an object")
    for s in STREAMS:
        if not isinstance(meta.get(s), dict):
            bad(f"missing {s} block (an object with width, height and K)")
            continue
        _check_size(meta[s], s, bad)
        _check_K(meta[s], s, bad)
    d = meta.get("depth") if isinstance(meta.get("depth"), dict) else {}
    enc = d.get("encoding")
    if d and enc not in DEPTH_ENCODINGS:
        bad(f"depth.encoding is {enc!r}, expected one of {DEPTH_ENCODINGS}")
    if enc == "kinect-disparity-11":
        m = d.get("disparity_to_depth")
        if not isinstance(m, dict):
            bad("depth.disparity_to_depth is required for kinect-disparity-11")
        elif m.get("model") != "inverse-linear" or not (_num(m.get("a")) and _num(m.get("b"))):
            bad(f"depth.disparity_to_depth must be {{'model': 'inverse-linear', 'a': number, 'b': number}}, got {m!r}")
    ir = meta.get("ir") if isinstance(meta.get("ir"), dict) else {}
    if ir and not (_int(ir.get("bits")) and 1 <= ir["bits"] <= 16):
        bad(f"ir.bits must be an integer in 1..16, got {ir.get('bits')!r}")
    rgb = meta.get("rgb") if isinstance(meta.get("rgb"), dict) else {}
    if rgb:
        if rgb.get("encoding") not in RGB_ENCODINGS:
            bad(f"rgb.encoding is {rgb.get('encoding')!r}, expected one of {RGB_ENCODINGS}")
        if "transfer" in rgb and rgb["transfer"] not in TRANSFERS:
            bad(f"rgb.transfer is {rgb['transfer']!r}, expected one of {TRANSFERS}")
        if "T_depth_rgb" in rgb:
            T = _matrix(rgb["T_depth_rgb"], 4, 4)
            why = "is not a 4x4 list of numbers" if T is None else rigid_problem(T)
            if why:
                bad(f"rgb.T_depth_rgb {why}")
    if "emitter" in meta:
        e = meta["emitter"]
        p = e.get("position_in_depth_m") if isinstance(e, dict) else None
        if not (isinstance(p, list) and len(p) == 3 and all(_num(v) for v in p)):
            bad(f"emitter.position_in_depth_m must be 3 numbers, got {p!r}")
    if "markers" in meta:
        _check_markers(meta["markers"], bad)
    if "phases" in meta:
        _check_phases(meta["phases"], bad)
    return problems


def _check_markers(mk, bad) -> None:
    if not isinstance(mk, dict):
        bad("markers must be an object")
        return
    if _matrix(mk.get("centers_m"), 4, 2) is None:
        bad(f"markers.centers_m must be 4 [x, y] pairs, got {mk.get('centers_m')!r}")
    if not (_num(mk.get("radius_m")) and mk["radius_m"] > 0):
        bad(f"markers.radius_m must be a positive number, got {mk.get('radius_m')!r}")
    box = mk.get("box_m")
    if not (isinstance(box, list) and len(box) == 3 and all(_num(v) and v > 0 for v in box)):
        bad(f"markers.box_m must be 3 positive numbers, got {box!r}")


def _check_phases(phases, bad) -> None:
    if not isinstance(phases, list):
        bad("phases must be a list")
        return
    for k, ph in enumerate(phases):
        if not (isinstance(ph, dict) and isinstance(ph.get("name"), str) and ph["name"]):
            bad(f"phases[{k}] must be an object with a non-empty name, got {ph!r}")
            continue
        if ph.get("target") == "mirror-ball" and not (_num(ph.get("ball_radius_m")) and ph["ball_radius_m"] > 0):
            bad(f"phases[{k}] ({ph['name']}) has a mirror-ball target but no positive ball_radius_m")


def load_meta(rec: str | Path) -> dict:
    """Read and check ``rec/recording.json``; raises the first :class:`RecordingError`."""
    p = Path(rec) / "recording.json"
    if not p.is_file():
        raise RecordingError("missing (not an AppFusion recording folder?)", p)
    try:
        meta = json.loads(p.read_text())
    except ValueError as e:   # JSONDecodeError, UnicodeDecodeError, integers over the digit limit
        line = getattr(e, "lineno", None)
        raise RecordingError(f"not valid JSON ({e})", p, line) from e
    problems = check_meta(meta, str(p))
    if problems:
        raise problems[0]
    return meta


def frame_file_name(stream: str, i: int) -> str:
    """The file a frame must live in: ``stream/NNNNNNNNN.png``."""
    return f"{stream}/{i:09d}.png"


def check_frame_entry(f, lineno: int, file: str, meta: dict, last: dict | None) -> list[RecordingError]:
    """Problems of one parsed frames.jsonl object; ``last`` is the previous good entry."""
    out: list[RecordingError] = []

    def bad(msg):
        out.append(RecordingError(msg, file, lineno))

    if not isinstance(f, dict):
        bad(f"must be a JSON object, got {type(f).__name__}")
        return out
    i, t, stream = f.get("i"), f.get("t"), f.get("stream")
    if not (_int(i) and i >= 0):
        bad(f"i must be a non-negative integer, got {i!r}")
    elif last is not None and i <= last["i"]:
        bad(f"i = {i} is not greater than the previous line's i = {last['i']}")
    if not (_num(t) and t >= 0):
        bad(f"t must be a non-negative number of seconds, got {t!r}")
    elif last is not None and t < last["t"]:
        bad(f"t = {t} runs backwards (previous line has t = {last['t']})")
    if stream not in STREAMS:
        bad(f"stream must be one of {STREAMS}, got {stream!r}")
    if not isinstance(f.get("phase"), str) or not f.get("phase"):
        bad(f"phase must be a non-empty string, got {f.get('phase')!r}")
    else:
        names = [p.get("name") for p in meta.get("phases", []) if isinstance(p, dict)]
        if "phases" in meta and f["phase"] not in names:
            bad(f"phase {f['phase']!r} is not listed in recording.json phases {names}")
    if _int(i) and stream in STREAMS and f.get("file") != frame_file_name(stream, i):
        bad(f"file must be {frame_file_name(stream, i)!r}, got {f.get('file')!r}")
    for key, ok in (("device_ts", _num), ("exposure", _num),
                    ("dropped_packets", lambda v: _int(v) and v >= 0)):
        if key in f and not ok(f[key]):
            bad(f"{key} has a malformed value {f[key]!r}")
    return out


def parse_frames_index(rec: str | Path, meta: dict) -> tuple[list[dict], list[RecordingError], list[str]]:
    """Parse ``frames.jsonl``: (good entries, problems, warnings).

    A last line that is cut off (no newline at the end and not valid JSON, the crash
    case) is dropped with a warning; every other malformed line is a problem.
    """
    p = Path(rec) / "frames.jsonl"
    name = str(p)
    if not p.is_file():
        return [], [RecordingError("missing", name)], []
    text = p.read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    entries: list[dict] = []
    problems: list[RecordingError] = []
    warnings: list[str] = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            if n < len(lines):
                problems.append(RecordingError("empty line", name, n))
            continue
        try:
            f = json.loads(line)
        except ValueError as e:   # JSONDecodeError, or an integer over Python's digit limit
            if n == len(lines):  # no newline after it: the write was cut off
                warnings.append(f"{name} line {n}: cut-off last line ignored ({len(line)} bytes)")
            else:
                problems.append(RecordingError(f"malformed JSON ({getattr(e, 'msg', e)})", name, n))
            continue
        bad = check_frame_entry(f, n, name, meta, entries[-1] if entries else None)
        if bad:
            problems.extend(bad)
        else:
            entries.append(f)
    return entries, problems, warnings


def check_image(img: np.ndarray | None, stream: str, meta: dict, file: str) -> list[RecordingError]:
    """Problems of one decoded frame image (as ``cv2.imread(..., IMREAD_UNCHANGED)`` gives it)."""
    if img is None:
        return [RecordingError("unreadable or not a PNG", file)]
    out = []
    m = meta[stream]
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    if (w, h) != (m["width"], m["height"]):
        out.append(RecordingError(f"size {w}x{h}, recording.json says {m['width']}x{m['height']}", file))
    if stream in ("depth", "ir"):
        if img.dtype != np.uint16 or ch != 1:
            out.append(RecordingError(f"must be 16-bit single-channel, got {img.dtype} with {ch} channels", file))
        elif stream == "depth" and meta["depth"]["encoding"] == "kinect-disparity-11" and img.max() > DISPARITY_MAX:
            out.append(RecordingError(f"disparity {int(img.max())} exceeds {DISPARITY_MAX}", file))
        elif stream == "ir" and img.max() > (1 << m["bits"]) - 1:
            out.append(RecordingError(f"IR value {int(img.max())} exceeds {m['bits']} bits", file))
    else:
        want = 1 if m["encoding"] == "bayer-grbg" else 3
        if img.dtype != np.uint8 or ch != want:
            out.append(RecordingError(f"rgb ({m['encoding']}) must be 8-bit with {want} channel(s), "
                                      f"got {img.dtype} with {ch}", file))
    return out


def _check_jsonl_poses(p: Path, frame_ids: set[int]) -> list[RecordingError]:
    out = []
    seen: set[int] = set()
    try:
        text = p.read_text()
    except ValueError as e:
        return [RecordingError(f"not UTF-8 text ({e})", p)]
    for n, line in enumerate(text.split("\n"), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError as e:
            out.append(RecordingError(f"malformed JSON ({getattr(e, 'msg', e)})", p, n))
            continue
        i = rec.get("i") if isinstance(rec, dict) else None
        if not _int(i):
            out.append(RecordingError(f"i must be an integer, got {i!r}", p, n))
            continue
        T = _matrix(rec.get("T_board_depth"), 4, 4)
        why = "is not a 4x4 list of numbers" if T is None else rigid_problem(T)
        if why:
            out.append(RecordingError(f"T_board_depth {why}", p, n))
        if i in seen:
            out.append(RecordingError(f"duplicate pose for frame {i}", p, n))
        if i not in frame_ids:
            out.append(RecordingError(f"pose for frame {i}, which frames.jsonl does not list", p, n))
        seen.add(i)
    missing = sorted(frame_ids - seen)
    if missing:
        out.append(RecordingError(f"no pose for {len(missing)} frame(s), first {missing[:5]}", p))
    return out


def check_object(z, file: str, n_materials: int | None) -> list[RecordingError]:
    """Problems of the ground-truth object arrays (a mapping of name -> array)."""
    out = []
    missing = [k for k in OBJECT_KEYS if k not in z]
    if missing:
        return [RecordingError(f"lacks {missing}", file)]
    v, f = np.asarray(z["vertices"]), np.asarray(z["faces"])
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        return [RecordingError(f"vertices must be finite (V, 3), got {v.shape}", file)]
    V = v.shape[0]
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer) or (f.size and (f.min() < 0 or f.max() >= V)):
        out.append(RecordingError(f"faces must be (F, 3) integers indexing {V} vertices", file))
    for k, shape in (("rho_d", (V, 3)), ("rho_s", (V, 3)), ("alpha", (V,)), ("cluster", (V,))):
        a = np.asarray(z[k])
        if a.shape != shape:
            out.append(RecordingError(f"{k} must have shape {shape}, got {a.shape}", file))
        elif k != "cluster" and not (np.isfinite(a).all() and (a >= 0).all()):
            out.append(RecordingError(f"{k} must be finite and non-negative", file))
    c = np.asarray(z["cluster"])
    if c.shape == (V,) and (not np.issubdtype(c.dtype, np.integer) or (c.size and c.min() < 0)
                            or (n_materials is not None and c.size and c.max() >= n_materials)):
        out.append(RecordingError(f"cluster must be integers indexing the {n_materials} materials", file))
    return out


def check_materials(mats, file: str) -> list[RecordingError]:
    if not (isinstance(mats, list) and mats):
        return [RecordingError("must be a non-empty list with one object per cluster", file)]
    out = []
    for k, m in enumerate(mats):
        if not (isinstance(m, dict) and isinstance(m.get("model"), str)):
            out.append(RecordingError(f"entry {k} must be an object with a model name", file))
        elif m["model"] == "ward":
            rs = m.get("rho_s")
            if not (_num(m.get("alpha")) and m["alpha"] > 0):
                out.append(RecordingError(f"entry {k}: ward alpha must be a positive number", file))
            if not (isinstance(rs, list) and len(rs) == 3 and all(_num(x) and x >= 0 for x in rs)):
                out.append(RecordingError(f"entry {k}: ward rho_s must be 3 non-negative numbers", file))
    return out


def check_groundtruth(rec: str | Path, meta: dict, entries: list[dict]) -> list[RecordingError]:
    """Problems of ``rec/groundtruth/`` (which must exist)."""
    gt = Path(rec) / "groundtruth"
    out = [RecordingError("missing", gt / g) for g in GROUNDTRUTH_REQUIRED if not (gt / g).is_file()]
    if (gt / "poses.jsonl").is_file():
        out += _check_jsonl_poses(gt / "poses.jsonl", {e["i"] for e in entries})
    n_mat = None
    if (gt / "materials.json").is_file():
        try:
            mats = json.loads((gt / "materials.json").read_text())
            out += check_materials(mats, str(gt / "materials.json"))
            n_mat = len(mats) if isinstance(mats, list) else None
        except ValueError as e:
            out.append(RecordingError(f"not valid JSON ({getattr(e, 'msg', e)})", gt / "materials.json",
                                      getattr(e, "lineno", None)))
    if (gt / "object.npz").is_file():
        try:
            with np.load(gt / "object.npz", allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except NPZ_ERRORS as e:
            out.append(RecordingError(f"not a readable npz ({e})", gt / "object.npz"))
        else:
            out += check_object(arrays, str(gt / "object.npz"), n_mat)
    env_phase = any(isinstance(p, dict) and p.get("target") == "mirror-ball" for p in meta.get("phases", []))
    if (gt / "ball.json").is_file() or env_phase:
        out += _check_ball(gt / "ball.json")
    if (gt / "environment.exr").is_file():
        from ..exr import read_exr

        try:
            env = read_exr(gt / "environment.exr")
            if env.ndim != 3 or env.shape[2] != 3 or env.shape[1] != 2 * env.shape[0]:
                out.append(RecordingError(f"must be an equirectangular RGB map (H, 2H, 3), got {env.shape}",
                                          gt / "environment.exr"))
            elif not (np.isfinite(env).all() and (env >= 0).all()):
                out.append(RecordingError("radiance must be finite and non-negative", gt / "environment.exr"))
        except ValueError as e:
            out.append(RecordingError(str(e), gt / "environment.exr"))
    return out


def _check_ball(p: Path) -> list[RecordingError]:
    if not p.is_file():
        return [RecordingError("missing (the recording has a mirror-ball phase)", p)]
    try:
        b = json.loads(p.read_text())
    except ValueError as e:
        return [RecordingError(f"not valid JSON ({getattr(e, 'msg', e)})", p, getattr(e, "lineno", None))]
    c = b.get("center_board_m") if isinstance(b, dict) else None
    if not (isinstance(c, list) and len(c) == 3 and all(_num(x) for x in c)):
        return [RecordingError(f"center_board_m must be 3 numbers, got {c!r}", p)]
    if not (_num(b.get("radius_m")) and b["radius_m"] > 0):
        return [RecordingError(f"radius_m must be a positive number, got {b.get('radius_m')!r}", p)]
    return []


def validate_recording(path: str | Path, groundtruth: bool = False, check_pixels: bool = True) -> list[str]:
    """Every problem of the recording at ``path``, as messages naming file and line; [] if valid.

    check_pixels: decode every frame image and check size, type and value range
    (otherwise only that each file exists).
    """
    rec = Path(path)
    try:
        meta = load_meta(rec)
    except RecordingError as e:
        return [str(e)]
    entries, problems, _ = parse_frames_index(rec, meta)
    import cv2

    for f in entries:
        p = rec / f["file"]
        if not p.is_file():
            problems.append(RecordingError(f"frame {f['i']} is listed but its file is missing", p))
        elif check_pixels:
            problems += check_image(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), f["stream"], meta, str(p))
    if groundtruth:
        if not (rec / "groundtruth").is_dir():
            problems.append(RecordingError("missing (synthetic recordings carry ground truth)", rec / "groundtruth"))
        else:
            problems += check_groundtruth(rec, meta, entries)
    return [str(p) for p in problems]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    paths = [a for a in args if not a.startswith("--")]
    if len(paths) != 1:
        print("usage: python -m appfusion.core.recording.validate REC_DIR [--groundtruth]", file=sys.stderr)
        return 2
    problems = validate_recording(paths[0], groundtruth="--groundtruth" in args)
    for p in problems:
        print(p)
    print(json.dumps({"ok": not problems, "problems": len(problems)}))
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
