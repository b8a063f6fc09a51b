"""Import an RGB-D folder in the 7-Scenes layout as a v1 recording (geometry-only runs).

Layout: ``camera-intrinsics.txt`` (3x3) and per frame ``frame-NNNNNN.color.jpg``,
``frame-NNNNNN.depth.png`` (uint16 millimetres; 0 or 65535 = no reading) and
``frame-NNNNNN.pose.txt`` (4x4 camera-to-world). Depth becomes ``depth-mm``, colour
``rgb``/``srgb``; depth and colour of one frame share ``t = k / fps``. The poses are the
reference trajectory: ``groundtruth/poses.jsonl`` holds each frame's ``T_board_depth``
(the 7-Scenes world is the board frame), rotation re-orthonormalised because the files
carry 4-5 digit rotations (the source matrix is kept as ``T_source``).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .writer import RecordingWriter, default_meta

FRAME_RE = re.compile(r"^frame-(\d{6})\.depth\.png$")


def is_7scenes(src: Path) -> bool:
    src = Path(src)
    return src.is_dir() and (src / "camera-intrinsics.txt").is_file() and any(src.glob("frame-*.depth.png"))


def _read_matrix(p: Path, shape: tuple[int, int]) -> np.ndarray:
    if not p.is_file():
        raise ValueError(f"{p}: missing")
    try:
        m = np.loadtxt(p, dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{p}: not a matrix of numbers ({e})") from e
    if m.shape != shape or not np.isfinite(m).all():
        raise ValueError(f"{p}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """The rigid transform closest to T (rotation part projected by SVD)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, T[:3, 3]
    return out


def import_7scenes(src: str | Path, out: str | Path, overwrite: bool = False, fps: float = 30.0,
                   phase: str = "geometry") -> Path:
    import cv2

    src, out = Path(src), Path(out)
    K = _read_matrix(src / "camera-intrinsics.txt", (3, 3))
    ids = sorted(int(m.group(1)) for p in src.iterdir() if (m := FRAME_RE.match(p.name)))
    if not ids:
        raise ValueError(f"{src}: no frame-NNNNNN.depth.png files")
    first = cv2.imread(str(src / f"frame-{ids[0]:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise ValueError(f"{src / f'frame-{ids[0]:06d}.depth.png'}: unreadable")
    h, w = first.shape[:2]
    try:
        meta = default_meta(device={"kind": "rgbd-folder", "model": "7-scenes", "serial": "", "source": "import"},
                            depth_encoding="depth-mm", depth_K=K, rgb_K=K, rgb_encoding="rgb",
                            rgb_transfer="srgb", T_depth_rgb=np.eye(4), phases=[{"name": phase}])
    except RecordingError as e:   # K is the only field taken from the source
        raise ValueError(f"{src / 'camera-intrinsics.txt'}: {e.message}") from e
    meta["depth"].update(width=w, height=h)
    meta["rgb"].update(width=w, height=h)
    meta["import"] = {"format": "7scenes", "source": str(src), "frames": len(ids),
                      "note": "colour uses the depth intrinsics and T_depth_rgb = identity, as the source gives one K"}
    with RecordingWriter(out, meta, overwrite=overwrite) as wr:
        for k in ids:
            stem = src / f"frame-{k:06d}"
            depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
            color = cv2.imread(f"{stem}.color.jpg", cv2.IMREAD_COLOR)
            if depth is None or depth.dtype != np.uint16 or depth.shape != (h, w):
                raise ValueError(f"{stem}.depth.png: expected a {w}x{h} 16-bit PNG")
            if color is None or color.shape[:2] != (h, w):
                raise ValueError(f"{stem}.color.jpg: expected a {w}x{h} colour JPEG")
            T = _read_matrix(Path(f"{stem}.pose.txt"), (4, 4))
            depth = np.where(depth == 65535, 0, depth).astype(np.uint16)
            t = round(k / fps, 6)
            for stream, img in (("depth", depth), ("rgb", np.ascontiguousarray(color[..., ::-1]))):
                i = wr.write_frame(stream, phase, t, img, source_frame=k)
                wr.write_pose(i, nearest_rigid(T), T_source=T.tolist())
    return out
