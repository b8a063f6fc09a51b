"""Read recordings in the AppFusion recording format v1 as a :class:`FrameSource`.

The reader is strict: recording.json and every frames.jsonl line are checked when the
recording is opened (errors name the file and line), and each image when it is decoded.
A cut-off last line (the crash case) is dropped with a warning.
"""
from __future__ import annotations

import json
import warnings
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from ..frames import STREAMS, Frame
from .errors import RecordingError
from .validate import NPZ_ERRORS, _int, _matrix, check_image, load_meta, parse_frames_index

_LINE_KEYS = ("i", "t", "phase", "stream", "file")


class GroundTruth:
    """Lazy accessors for ``groundtruth/``; each is None when its file is absent."""

    def __init__(self, folder: Path):
        self.folder = folder

    def _path(self, name: str) -> Path | None:
        p = self.folder / name
        return p if p.is_file() else None

    def json(self, name: str):
        """Any JSON file of the folder, parsed, or None."""
        p = self._path(name)
        if p is None:
            return None
        try:
            return json.loads(p.read_text())
        except ValueError as e:   # JSONDecodeError, UnicodeDecodeError, integers over the digit limit
            raise RecordingError(f"not valid JSON ({getattr(e, 'msg', e)})", p, getattr(e, "lineno", None)) from e

    def npz(self, name: str) -> dict[str, np.ndarray] | None:
        """Any npz file of the folder as a dict of arrays, or None."""
        p = self._path(name)
        if p is None:
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except NPZ_ERRORS as e:
            raise RecordingError(f"not a readable npz ({e})", p) from e

    def jsonl(self, name: str) -> list[dict] | None:
        p = self._path(name)
        if p is None:
            return None
        try:
            text = p.read_text()
        except ValueError as e:
            raise RecordingError(f"not UTF-8 text ({e})", p) from e
        out = []
        for n, line in enumerate(text.split("\n"), 1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except ValueError as e:
                    raise RecordingError(f"malformed JSON ({getattr(e, 'msg', e)})", p, n) from e
        return out

    @cached_property
    def poses(self) -> dict[int, np.ndarray] | None:
        """Frame index -> T_board_depth (4, 4) float64."""
        rows = self.jsonl("poses.jsonl")
        if rows is None:
            return None
        out = {}
        for k, r in enumerate(rows):
            T = _matrix(r.get("T_board_depth"), 4, 4) if isinstance(r, dict) else None
            if T is None or not _int(r.get("i")):
                raise RecordingError(f"pose {k + 1} needs an integer i and a 4x4 T_board_depth, got {r!r:.80}",
                                     self._path("poses.jsonl"))
            out[r["i"]] = T
        return out

    @cached_property
    def object(self) -> dict[str, np.ndarray] | None:
        """vertices (V,3), faces (F,3), rho_d (V,3), rho_s (V,3), alpha (V,), cluster (V,), ..."""
        return self.npz("object.npz")

    @cached_property
    def materials(self) -> list[dict] | None:
        return self.json("materials.json")

    @cached_property
    def environment(self) -> np.ndarray | None:
        """Equirectangular radiance (H, 2H, 3) float32 in the board frame."""
        p = self._path("environment.exr")
        if p is None:
            return None
        from ..exr import read_exr

        try:
            return read_exr(p)
        except ValueError as e:   # read_exr does not always name the file
            raise RecordingError(f"not a readable EXR ({e})", p) from e

    @cached_property
    def ball(self) -> dict | None:
        """{"center_board_m": [x, y, z], "radius_m": r}."""
        return self.json("ball.json")


class RecordingSource:
    """A recording folder as a FrameSource.

    ``meta`` is recording.json; ``entries`` the parsed frames.jsonl lines; ``warnings``
    what was tolerated (a cut-off last line).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RecordingError("no such recording folder", self.path)
        self.meta = load_meta(self.path)
        entries, problems, warns = parse_frames_index(self.path, self.meta)
        if problems:
            raise problems[0]
        self.entries = entries
        self.warnings = warns
        for w in warns:
            warnings.warn(w, stacklevel=2)

    def __len__(self) -> int:
        return len(self.entries)

    @cached_property
    def groundtruth(self) -> GroundTruth | None:
        gt = self.path / "groundtruth"
        return GroundTruth(gt) if gt.is_dir() else None

    def phases(self) -> list[str]:
        """Phase names in recording.json order (or in frame order when it lists none)."""
        if "phases" in self.meta:
            return [p["name"] for p in self.meta["phases"]]
        return list(dict.fromkeys(e["phase"] for e in self.entries))

    def read_image(self, entry: dict) -> np.ndarray:
        """Decode one frame's image, checked against recording.json."""
        import cv2

        p = self.path / entry["file"]
        if not p.is_file():
            raise RecordingError(f"frame {entry['i']} is listed but its file is missing", p)
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        problems = check_image(img, entry["stream"], self.meta, str(p))
        if problems:
            raise problems[0]
        return np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else img

    def frames(self, phase: str | None = None, streams: tuple[str, ...] | None = None,
               start: int = 0) -> Iterator[Frame]:
        """Frames in order with decoded arrays (depth/ir uint16, rgb uint8 (H, W) or (H, W, 3))."""
        if streams is not None:
            unknown = set(streams) - set(STREAMS)
            if unknown:
                raise ValueError(f"frames: unknown stream(s) {sorted(unknown)}, expected some of {STREAMS}")
        for e in self.entries:
            if e["i"] < start or (phase is not None and e["phase"] != phase) or \
                    (streams is not None and e["stream"] not in streams):
                continue
            extra = {k: v for k, v in e.items() if k not in _LINE_KEYS}
            yield Frame(e["i"], float(e["t"]), e["phase"], e["stream"], self.read_image(e), extra)
