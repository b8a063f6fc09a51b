"""The asset on disk: mesh.obj with UVs, one single-layer EXR per map, clusters.json.

Every file is written beside its target and renamed into place, so an interrupted export
never leaves a half-written file under a final name.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..exr import atomic_write, write_exr

# Map name -> file. Scalar maps hold one channel (Y), colour maps RGB.
MAP_FILES = {
    "albedo": "albedo.exr",              # ρd, linear RGB
    "specular": "specular.exr",          # ρs, linear RGB
    "roughness": "roughness.exr",        # Principled Roughness
    "alpha": "alpha.exr",                # Ward α
    "clusters": "clusters.exr",          # cluster id (float; -1 outside every chart's reach)
    "coverage": "coverage.exr",          # 1 where ρd was seen, 0 where it was filled
    "highlight": "highlight.exr",        # 1 where the IR saw the point's highlight, 0 where its cluster was voted
    "specular_level": "specular_level.exr",  # Principled Specular IOR Level
    "specular_tint": "specular_tint.exr",    # Principled Specular Tint
}


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
              normals: np.ndarray | None = None) -> Path:
    """Wavefront OBJ with one UV (and optionally one normal) per vertex; faces (F, 3) 0-based."""
    path = Path(path)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64) + 1
    lines = ["# AppFusion asset: board frame, metres, z up", f"# {len(v)} vertices, {len(f)} faces"]
    lines += [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in np.asarray(uv, np.float64)]
    if normals is not None:
        lines += [f"vn {a:.5f} {b:.5f} {c:.5f}" for a, b, c in np.asarray(normals, np.float64)]
        lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in f]
    else:
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f]
    write_text(path, "\n".join(lines) + "\n")
    return path


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """vertices (V, 3) float32, faces (F, 3) int32, uv (V, 2) float32 and normals (V, 3)
    float32 (None when the file has none) from an OBJ written by ``write_obj`` (one UV and
    normal per vertex, triangles)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    v, vt, vn, f = [], [], [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        tag, _, rest = line.partition(" ")
        if tag == "v":
            v.append(rest.split())
        elif tag == "vt":
            vt.append(rest.split()[:2])
        elif tag == "vn":
            vn.append(rest.split())
        elif tag == "f":
            corners = rest.split()
            if len(corners) != 3:
                raise ValueError(f"{path}:{n}: expected triangles, got a face with {len(corners)} corners")
            ids = [c.split("/") for c in corners]
            if any(len(c) < 2 or c[0] != c[1] or (len(c) > 2 and c[2] != c[0]) for c in ids):
                raise ValueError(f"{path}:{n}: expected one UV (and normal) per vertex (f v/v or v/v/v ...), "
                                 f"got {rest!r}")
            f.append([c[0] for c in ids])
    verts = np.asarray(v, np.float32).reshape(-1, 3)
    uv = np.asarray(vt, np.float32).reshape(-1, 2)
    faces = np.asarray(f, np.int64).reshape(-1, 3) - 1
    if len(uv) != len(verts):
        raise ValueError(f"{path}: {len(verts)} vertices but {len(uv)} UVs")
    normals = np.asarray(vn, np.float32).reshape(-1, 3) if vn else None
    if normals is not None and len(normals) != len(verts):
        raise ValueError(f"{path}: {len(verts)} vertices but {len(normals)} normals")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"{path}: face index out of range for {len(verts)} vertices")
    return verts, faces.astype(np.int32), uv, normals


def write_maps(out_dir: str | Path, maps: dict[str, np.ndarray]) -> dict[str, str]:
    """Write each map of ``maps`` (names from MAP_FILES; (H, W) or (H, W, 3)) -> {name: path}."""
    out_dir = Path(out_dir)
    paths = {}
    for name, img in maps.items():
        if name not in MAP_FILES:
            raise ValueError(f"unknown map {name!r}; maps are {', '.join(MAP_FILES)}")
        paths[name] = str(write_exr(out_dir / MAP_FILES[name], img))
    return paths


def write_json(path: str | Path, data, **dumps) -> Path:
    return write_text(path, json.dumps(data, indent=1, **dumps) + "\n")


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (``core.exr.atomic_write``: a full disk raises
    DiskFullError naming ``path`` and leaves the old file)."""
    path = Path(path)
    with atomic_write(path) as tmp:
        tmp.write_text(text)
    return path
