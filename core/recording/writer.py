"""Write recordings in the AppFusion recording format v1.

Crash safety is the point: recording.json is written first and replaced atomically;
every frame image is complete on disk (temporary name, then rename) before its line is
appended to frames.jsonl and flushed, so a crash leaves a valid recording of every
frame listed.
"""
from __future__ import annotations

import json
import os
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..frames import STREAMS
from .errors import RecordingError
from .validate import (FORMAT, check_image, check_materials, check_meta, check_object,
                       frame_file_name, rigid_problem)

def default_meta(*, device: dict | None = None, depth_encoding: str = "kinect-disparity-11",
                 disparity_a: float = -0.0030711016, disparity_b: float = 3.3309495161,
                 depth_K=None, ir_K=None, rgb_K=None, T_depth_rgb=None,
                 rgb_encoding: str = "bayer-grbg", rgb_transfer: str = "linear",
                 emitter_position_m=(0.075, 0.0, 0.0),
                 marker_centers_m=((0.15, 0.15), (-0.15, 0.15), (-0.15, -0.15), (0.15, -0.15)),
                 marker_radius_m: float = 0.02, box_m=(0.25, 0.25, 0.35),
                 phases: list[dict] | None = None, created: str | None = None) -> dict:
    """A valid recording.json dict with the Kinect v1 defaults of the format spec.

    Every block can be overridden; the result passes :func:`check_meta`.
    """
    def mat(x):
        return np.asarray(x, np.float64).tolist()

    depth = {"width": 640, "height": 480, "encoding": depth_encoding,
             "K": mat(depth_K if depth_K is not None else [[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])}
    if depth_encoding == "kinect-disparity-11":
        depth["disparity_to_depth"] = {"model": "inverse-linear", "a": disparity_a, "b": disparity_b}
    meta = {
        "format": FORMAT,
        "version": 1,
        "created": created or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "device": device or {"kind": "kinect-v1", "model": "1414", "serial": "", "source": "usb"},
        "depth": depth,
        "ir": {"width": 640, "height": 488, "bits": 10,
               "K": mat(ir_K if ir_K is not None else [[580.0, 0, 319.5], [0, 580.0, 243.5], [0, 0, 1]])},
        "rgb": {"width": 640, "height": 480, "encoding": rgb_encoding, "transfer": rgb_transfer,
                "K": mat(rgb_K if rgb_K is not None else [[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]),
                "T_depth_rgb": mat(T_depth_rgb if T_depth_rgb is not None else
                                   [[1, 0, 0, 0.025], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])},
        "emitter": {"position_in_depth_m": [float(v) for v in emitter_position_m]},
        "markers": {"centers_m": mat(marker_centers_m), "radius_m": float(marker_radius_m),
                    "box_m": [float(v) for v in box_m]},
        "phases": phases if phases is not None else [
            {"name": "environment", "target": "mirror-ball", "ball_radius_m": 0.05},
            {"name": "geometry"}, {"name": "reflectance"}, {"name": "albedo"}],
    }
    problems = check_meta(meta, "default_meta")
    if problems:
        raise problems[0]
    return meta


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


class RecordingWriter:
    """Writes one recording folder.

    >>> with RecordingWriter(out, default_meta()) as w:
    ...     w.write_frame("depth", "geometry", 0.0, raw_uint16)
    """

    def __init__(self, path: str | Path, meta: dict, overwrite: bool = False):
        self.path = Path(path)
        problems = check_meta(meta, str(self.path / "recording.json"))
        if problems:
            raise problems[0]
        if self.path.exists():
            if not overwrite:
                raise FileExistsError(f"{self.path}: already exists (pass overwrite=True to replace it)")
            if any(self.path.iterdir()) and not (self.path / "recording.json").is_file():
                raise FileExistsError(f"{self.path}: exists and is not a recording; refusing to delete it")
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True)
        self.meta = meta
        self.write_meta(meta)
        for s in STREAMS:
            (self.path / s).mkdir()
        self._index = open(self.path / "frames.jsonl", "a", encoding="utf-8")
        self._poses = None
        self._next_i = 0
        self._last_t = 0.0
        self.n_frames = 0

    # -- metadata and frames -------------------------------------------------------------
    def write_meta(self, meta: dict) -> None:
        """Replace recording.json atomically (e.g. to add what was learnt while recording)."""
        problems = check_meta(meta, str(self.path / "recording.json"))
        if problems:
            raise problems[0]
        self.meta = meta
        _atomic_write_text(self.path / "recording.json", json.dumps(meta, indent=2, default=_jsonable) + "\n")

    def write_frame(self, stream: str, phase: str, t: float, image: np.ndarray, **extra) -> int:
        """Write one frame: its PNG in full, then its frames.jsonl line. Returns its index i.

        image: depth/ir (H, W) uint16; rgb (H, W) uint8 Bayer or (H, W, 3) uint8 RGB,
        matching the stream's block in recording.json. extra: optional line fields
        (``device_ts``, ``exposure``, ``dropped_packets``, ...).
        """
        import cv2

        if self._index is None:
            raise RecordingError("write_frame after close()", self.path / "frames.jsonl")
        if stream not in STREAMS:
            raise ValueError(f"write_frame: stream must be one of {STREAMS}, got {stream!r}")
        t = float(t)
        if not (np.isfinite(t) and t >= self._last_t):
            raise ValueError(f"write_frame: t = {t} must be finite and not before the previous frame ({self._last_t})")
        names = [p["name"] for p in self.meta.get("phases", [])]
        if "phases" in self.meta and phase not in names:
            raise ValueError(f"write_frame: phase {phase!r} is not in recording.json phases {names}")
        image = np.asarray(image)
        i = self._next_i
        rel = frame_file_name(stream, i)
        problems = check_image(image, stream, self.meta, rel)
        if problems:
            raise problems[0]
        data = image[..., ::-1] if image.ndim == 3 else image  # cv2 stores BGR
        target = self.path / rel
        tmp = target.with_name(f"{i:09d}.tmp.png")
        # zlib level 1: frames arrive at 30 fps per stream; higher levels gain little size.
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(data), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"{tmp}: could not write the frame image")
        os.replace(tmp, target)
        line = {"i": i, "t": t, "phase": phase, "stream": stream, "file": rel}
        line.update(extra)
        self._index.write(json.dumps(line, default=_jsonable) + "\n")
        self._index.flush()
        self._next_i = i + 1
        self._last_t = t
        self.n_frames += 1
        return i

    # -- ground truth (synthetic recordings) -----------------------------------------------
    @property
    def groundtruth_dir(self) -> Path:
        d = self.path / "groundtruth"
        d.mkdir(exist_ok=True)
        return d

    def write_pose(self, i: int, T_board_depth: np.ndarray, **extra) -> None:
        """Append frame i's true depth-camera pose (4, 4) to groundtruth/poses.jsonl."""
        T = np.asarray(T_board_depth, np.float64)
        why = rigid_problem(T)
        if why:
            raise ValueError(f"write_pose: frame {i}: T_board_depth {why}")
        if self._poses is None:
            self._poses = open(self.groundtruth_dir / "poses.jsonl", "a", encoding="utf-8")
        rec = {"i": int(i), "T_board_depth": T.tolist()}
        rec.update(extra)
        self._poses.write(json.dumps(rec, default=_jsonable) + "\n")
        self._poses.flush()

    def write_groundtruth_poses(self, poses: Mapping[int, np.ndarray] | Iterable[tuple[int, np.ndarray]]) -> None:
        """Append many poses: a dict i -> (4, 4) or (i, T) pairs."""
        items = poses.items() if isinstance(poses, Mapping) else poses
        for i, T in items:
            self.write_pose(i, T)

    def write_groundtruth(self, *, object: Mapping[str, np.ndarray] | None = None,
                          materials: list[dict] | None = None, environment: np.ndarray | None = None,
                          ball: dict | None = None, extra: Mapping[str, object] | None = None) -> None:
        """Write ground-truth files, each atomically.

        object: arrays vertices (V,3), faces (F,3), rho_d (V,3), rho_s (V,3), alpha (V,),
        cluster (V,) (more keys allowed) -> object.npz. materials: one dict per cluster ->
        materials.json. environment: (H, 2H, 3) equirect radiance, board frame ->
        environment.exr. ball: {"center_board_m": [3], "radius_m": r} -> ball.json.
        extra: more files by name, ``*.json`` (JSON-able) or ``*.npz`` (dict of arrays).
        """
        gt = self.groundtruth_dir
        if materials is not None:
            problems = check_materials(materials, str(gt / "materials.json"))
            if problems:
                raise problems[0]
            _atomic_write_text(gt / "materials.json", json.dumps(materials, indent=1, default=_jsonable) + "\n")
        if object is not None:
            n_mat = len(materials) if materials is not None else None
            problems = check_object(object, str(gt / "object.npz"), n_mat)
            if problems:
                raise problems[0]
            self._write_npz(gt / "object.npz", object)
        if environment is not None:
            from ..exr import write_exr

            env = np.asarray(environment, np.float32)
            if env.ndim != 3 or env.shape[2] != 3 or env.shape[1] != 2 * env.shape[0]:
                raise ValueError(f"write_groundtruth: environment must be (H, 2H, 3), got {env.shape}")
            write_exr(gt / "environment.exr", env)
        if ball is not None:
            _atomic_write_text(gt / "ball.json", json.dumps(ball, default=_jsonable) + "\n")
        for name, value in (extra or {}).items():
            if name.endswith(".json"):
                _atomic_write_text(gt / name, json.dumps(value, indent=1, default=_jsonable) + "\n")
            elif name.endswith(".npz"):
                self._write_npz(gt / name, value)
            else:
                raise ValueError(f"write_groundtruth: extra file {name!r} must end in .json or .npz")

    @staticmethod
    def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, path)

    # -- lifetime ---------------------------------------------------------------------------
    def close(self) -> None:
        for f in (self._index, self._poses):
            if f is not None:
                f.close()
        self._index = self._poses = None

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
