"""UV atlas by xatlas.

xatlas splits vertices along chart seams (and the mesh is cut into pieces before it,
see ``_PIECE_FACES``), so the atlas has its own vertex list:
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

# Faces per piece the mesh is cut into before xatlas sees it (in units of the mean face).
# On a smooth surface xatlas grows charts of tens of thousands of faces; when LSCM folds
# one, its fallback (PiecewiseParam) is quadratic in the chart and took minutes on a 60k-
# point sphere. Pieces go in as separate meshes, which xatlas never joins, so no chart
# can be larger. 2000 took the saved spot and fig7 scans from 125 / 183 s to 14 / 13 s,
# and the 100k-point sphere from over 15 minutes to seconds (docs/asset.md).
_PIECE_FACES = 2000.0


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
    x = (vertices - vertices.mean(0)) * scale
    atlas = xatlas.Atlas()
    pieces = []
    order, piece_face_lists = _pieces(x, faces.astype(np.int64))
    for piece_faces in piece_face_lists:
        piece_vertices, local = np.unique(piece_faces.ravel(), return_inverse=True)
        atlas.add_mesh(np.ascontiguousarray(x[piece_vertices], np.float32),
                       np.ascontiguousarray(local.reshape(-1, 3), np.uint32))
        pieces.append(piece_vertices)
    pack = xatlas.PackOptions()
    pack.texels_per_unit = float(texture_size * np.sqrt(_SURFACE_FILL / len(faces)))
    pack.padding = int(padding_px)
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    sources, face_blocks, uv_blocks, offset = [], [], [], 0
    for i, piece_vertices in enumerate(pieces):
        vmapping, indices, uvs = atlas[i]
        sources.append(piece_vertices[vmapping])
        face_blocks.append(indices.astype(np.int64) + offset)
        uv_blocks.append(uvs)
        offset += len(vmapping)
    vmapping, uvs = np.concatenate(sources), np.concatenate(uv_blocks)
    indices = np.empty((len(faces), 3), np.int64)
    indices[order] = np.concatenate(face_blocks)  # back in the input's face order
    # xatlas normalises u and v by the atlas's own width and height; rescale to one
    # square so texels stay square whatever the packed aspect ratio.
    w, h = atlas.width, atlas.height
    uvs = uvs * (np.array([w, h], np.float32) / max(w, h))
    return UVAtlas(vmapping.astype(np.int64), indices.astype(np.int32), uvs.astype(np.float32),
                   int(atlas.chart_count))


def _pieces(x: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Faces (F, 3) grouped by the cube of side sqrt(_PIECE_FACES) that holds their centroid;
    ``x (V, 3)`` is scaled to a mean face area of 1, so a surface crossing a cube leaves
    about _PIECE_FACES faces in it. Returns the face order (F,) that lists the pieces one
    after another, and the pieces as (Fi, 3) arrays of input vertex indices."""
    cell = np.floor(x[faces].mean(1) / np.sqrt(_PIECE_FACES)).astype(np.int64)
    _, piece = np.unique(cell, axis=0, return_inverse=True)
    piece = piece.ravel()
    order = np.argsort(piece, kind="stable")
    bounds = np.cumsum(np.bincount(piece))[:-1]
    return order, np.split(faces[order], bounds)
