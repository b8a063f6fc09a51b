"""UV atlas by xatlas.

xatlas splits vertices along chart seams, so the atlas has its own vertex list:
``vertex_source`` says which input vertex each atlas vertex copies.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class UVAtlas:
    """vertex_source (A,) int64 into the input vertices; faces (F, 3) int32 into atlas
    vertices; uv (A, 2) float32 in [0, 1], v up (Blender's convention)."""

    vertex_source: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    n_charts: int


# Fraction of the map the surface is scaled to cover before packing. xatlas's own
# choice (texels_per_unit = 0) shrinks a ball-pivoting mesh's many small charts to
# sub-texel faces; and packing into a fixed resolution is several times slower than
# packing at a chosen scale. At 0.4 the packed atlas of a 100k-point scan came out
# just under the map size (30k points: 908² for a 1024² map at 0.3, 1090² at 0.5).
_SURFACE_FILL = 0.4


def unwrap(vertices: np.ndarray, faces: np.ndarray, texture_size: int = 2048,
           padding_px: int = 2) -> UVAtlas:
    """Charts and packing for ``vertices (V, 3)``, ``faces (F, 3)`` at ``texture_size``².

    ``padding_px`` texels are left between charts, so that dilation has room to extend
    every chart past its seam before it meets its neighbour.
    """
    import xatlas

    vertices = np.ascontiguousarray(vertices, np.float32)
    faces = np.ascontiguousarray(faces, np.uint32)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces: expected (F > 0, 3), got shape {faces.shape}")
    if faces.max() >= len(vertices):
        raise ValueError(f"faces: index {int(faces.max())} out of range for {len(vertices)} vertices")
    tri = vertices[faces.astype(np.int64)].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    if not area > 0:
        raise ValueError("faces: the mesh has zero surface area; nothing to unwrap")
    # xatlas takes a face whose area is under FLT_EPSILON (1.2e-7) in the input's units for
    # degenerate, leaves it out of every chart and gives it uv (0, 0). In metres that was a
    # third of a 100k-point scan's faces (0.06 mm^2 median), all textured by one texel, and
    # their holes cut the charts up (9,081 charts; 93 once scaled). Scaled to a mean face
    # area of 1, every face counts; the charts and uv do not depend on the scale otherwise.
    scale = np.sqrt(len(faces) / area)
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray((vertices - vertices.mean(0)) * scale, np.float32), faces)
    pack = xatlas.PackOptions()
    pack.texels_per_unit = float(texture_size * np.sqrt(_SURFACE_FILL / len(faces)))
    pack.padding = int(padding_px)
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    vmapping, indices, uvs = atlas[0]
    # xatlas normalises u and v by the atlas's own width and height; rescale to one
    # square so texels stay square whatever the packed aspect ratio.
    w, h = atlas.width, atlas.height
    uvs = uvs * (np.array([w, h], np.float32) / max(w, h))
    return UVAtlas(vmapping.astype(np.int64), indices.astype(np.int32), uvs.astype(np.float32),
                   int(atlas.chart_count))
