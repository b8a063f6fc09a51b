"""Texture baking: per-vertex values to UV-space maps, with dilation across seams.

The atlas is rasterised once into a ``TexelMap`` (which face covers each texel centre,
and where in it); every map is then an interpolation of per-vertex values through
that map, and the gutter texels outside the charts copy their nearest chart texel
(``dilate``), so bilinear lookups at a seam never blend in the empty background.

Images are top-down (row 0 is v = 1), as everywhere in ``core``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK_TEXELS = 4_000_000  # candidate texels per vectorised batch (memory ~ 100 MB)


@dataclass
class TexelMap:
    """face (H, W) int32 (-1 = no face), bary (H, W, 3) float32 barycentrics in that face,
    source (H, W) int64: flat index of the covered texel a gutter texel copies (itself if
    covered; -1 if nothing was within reach)."""

    face: np.ndarray
    bary: np.ndarray
    source: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        return self.face >= 0


def rasterize(uv: np.ndarray, faces: np.ndarray, size: int, dilate_px: int = 8) -> TexelMap:
    """Which face of ``faces (F, 3)`` over ``uv (A, 2)`` covers each texel centre of a size² map."""
    uv = np.asarray(uv, np.float64)
    faces = np.asarray(faces, np.int64)
    px = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size], axis=1)  # texel centres at i + 0.5
    tri = px[faces]  # (F, 3, 2)
    lo = np.clip(np.ceil(tri.min(axis=1) - 0.5), 0, size - 1).astype(np.int64)
    hi = np.clip(np.floor(tri.max(axis=1) - 0.5), 0, size - 1).astype(np.int64)
    extent = np.maximum(hi - lo + 1, 0)  # (F, 2) texels spanned in x, y
    face_map = np.full(size * size, -1, np.int32)
    bary_map = np.zeros((size * size, 3), np.float32)
    # Faces grouped by the larger side of their box (rounded up to a power of two), so
    # each group is one dense (T, s, s) batch with little padding.
    side = extent.max(axis=1)
    keys = np.where(side > 0, np.ceil(np.log2(np.maximum(side, 1))).astype(np.int64), -1)
    for k in np.unique(keys[keys >= 0]):
        s = 1 << int(k)
        ids = np.nonzero(keys == k)[0]
        step = max(1, _CHUNK_TEXELS // (s * s))
        grid = np.arange(s)
        for c in range(0, len(ids), step):
            f = ids[c:c + step]
            gx = lo[f, 0, None, None] + grid[None, None, :]  # (T, 1, s)
            gy = lo[f, 1, None, None] + grid[None, :, None]  # (T, s, 1)
            gx, gy = np.broadcast_arrays(gx, gy)
            b = _barycentric(tri[f], gx + 0.5, gy + 0.5)  # (T, s, s, 3)
            inside = ((b >= -1e-7).all(axis=-1)
                      & (gx <= hi[f, 0, None, None]) & (gy <= hi[f, 1, None, None]))
            t, yy, xx = np.nonzero(inside)
            flat = gy[t, yy, xx] * size + gx[t, yy, xx]
            face_map[flat] = f[t]
            bary_map[flat] = b[t, yy, xx]
    face_map = face_map.reshape(size, size)
    return TexelMap(face_map, bary_map.reshape(size, size, 3), dilate_sources(face_map >= 0, dilate_px))


def _barycentric(tri: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Barycentrics (T, s, s, 3) of points (x, y) in triangles ``tri (T, 3, 2)``; degenerate -> -1."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)[:, None, None]
    dx, dy = x - c[:, 0, None, None], y - c[:, 1, None, None]
    l0 = ((b[:, 1] - c[:, 1])[:, None, None] * dx + (c[:, 0] - b[:, 0])[:, None, None] * dy) / den
    l1 = ((c[:, 1] - a[:, 1])[:, None, None] * dx + (a[:, 0] - c[:, 0])[:, None, None] * dy) / den
    out = np.stack([l0, l1, 1.0 - l0 - l1], axis=-1)
    out[~ok] = -1.0
    return out


def dilate_sources(valid: np.ndarray, n_px: int) -> np.ndarray:
    """For each texel, the flat index of a valid texel at most ``n_px`` steps away (8-neighbour
    steps, nearest first), itself when valid, -1 when none is in reach. ``valid (H, W) bool``."""
    h, w = valid.shape
    src = np.where(valid.ravel(), np.arange(h * w), -1).reshape(h, w)
    for _ in range(int(n_px)):
        empty = src < 0
        if not empty.any():
            break
        new = src.copy()
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
            shifted = np.full_like(src, -1)
            ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
            xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
            shifted[yd, xd] = src[ys, xs]
            take = (new < 0) & (shifted >= 0)
            new[take] = shifted[take]
        if (new == src).all():
            break
        src = new
    return src


def bake_vertex_values(tmap: TexelMap, faces: np.ndarray, values: np.ndarray,
                       background: float = 0.0) -> np.ndarray:
    """Interpolate ``values (A,) or (A, C)`` per atlas vertex over the faces; gutter texels
    are dilated copies. Returns (H, W) or (H, W, C) float32."""
    values = np.asarray(values, np.float32)
    scalar = values.ndim == 1
    v = values[:, None] if scalar else values
    h, w = tmap.face.shape
    out = np.full((h * w, v.shape[1]), background, np.float32)
    cov = tmap.face.ravel() >= 0
    corners = np.asarray(faces)[tmap.face.ravel()[cov]]  # (n, 3)
    b = tmap.bary.reshape(-1, 3)[cov]
    out[cov] = np.einsum("nk,nkc->nc", b, v[corners])
    out = _spread(out, tmap.source)
    out = out.reshape(h, w, -1)
    return out[..., 0] if scalar else out


def bake_vertex_labels(tmap: TexelMap, faces: np.ndarray, labels: np.ndarray,
                       background: int = -1) -> np.ndarray:
    """The label of the nearest corner (largest barycentric) per texel: (H, W) int32, no blending."""
    h, w = tmap.face.shape
    out = np.full(h * w, background, np.int32)
    cov = tmap.face.ravel() >= 0
    corners = np.asarray(faces)[tmap.face.ravel()[cov]]
    pick = tmap.bary.reshape(-1, 3)[cov].argmax(axis=1)
    out[cov] = np.asarray(labels, np.int32)[corners[np.arange(len(corners)), pick]]
    return _spread(out[:, None], tmap.source)[:, 0].reshape(h, w)


def _spread(flat: np.ndarray, source: np.ndarray) -> np.ndarray:
    src = source.ravel()
    reach = src >= 0
    out = flat.copy()
    out[reach] = flat[src[reach]]
    return out


def fill_unseen(values: np.ndarray, seen: np.ndarray, faces: np.ndarray,
                max_rings: int = 10_000) -> np.ndarray:
    """Values (V, C) or (V,) with the unseen vertices filled from their seen neighbours.

    Rings grow inward from the seen region over the mesh edges: each step, an unseen
    vertex next to filled ones takes their mean. Vertices in components with nothing seen
    take the mean of all seen values (zero if nothing at all was seen).
    """
    values = np.asarray(values, np.float32)
    scalar = values.ndim == 1
    out = (values[:, None] if scalar else values).copy()
    known = np.asarray(seen, bool).copy()
    n = len(out)
    if known.shape != (n,):
        raise ValueError(f"seen: shape {known.shape} does not match {n} values")
    faces = np.asarray(faces, np.int64)
    e = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    a, b = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])
    for _ in range(max_rings):
        if known.all():
            break
        step = known[b] & ~known[a]  # edges from a filled vertex b into an unfilled a
        if not step.any():
            break
        cnt = np.bincount(a[step], minlength=n)
        sums = np.stack([np.bincount(a[step], weights=out[b[step], c], minlength=n)
                         for c in range(out.shape[1])], axis=1)
        new = cnt > 0
        out[new] = (sums[new] / cnt[new, None]).astype(np.float32)
        known |= new
    if not known.all():
        seen_mask = np.asarray(seen, bool)
        out[~known] = out[seen_mask].mean(axis=0) if seen_mask.any() else 0.0
    return out[:, 0] if scalar else out
