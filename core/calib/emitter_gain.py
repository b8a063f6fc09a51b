"""The emitter's gain per direction, measured on the white sheet (beyond paper §6).

The Kinect's emitter lights the scene through a fixed speckle pattern: the light reaching
a point carries the gain g of the pattern cell that the point's direction from the
emitter falls in, and the pattern is fixed in the emitter's frame. The paper models g as
noise, a shifted Gamma (k 1.6, theta 2.8: a spread of 45 % about its mean), that the HBSAB
averages out. It averages out only where a buffer entry gathers many cells. Where it
gathers few, as in a sharp or grazing part of a lobe, the spread biases the fit
(docs/reflectometry.md, "The emitter's gain map"). A white sheet with known geometry
gives ``s = (counts - bg)^(1/gamma) d_e^2 / cos_i = c^(1/gamma) g`` at every pixel, so the
mean of s per cell over the sheet views is g cell by cell, up to one scale. The
reflectance stage divides it out of each IR sample.

Cells: one IR pixel at the IR camera's focal length, in the emitter's frame (the depth
camera's axes, the origin at the emitter), centred on the emitter's axis, and wide enough
for the directions the camera sees at ``z_min_m`` and beyond (the baseline's parallax).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A cell's mean from fewer sheet samples is too noisy to divide by: such a cell keeps gain 1.
MIN_SAMPLES = 4


@dataclass(frozen=True)
class EmitterGrid:
    """The gain map's cells: (height, width) of them, f_px cells per unit tangent, centred."""

    f_px: float
    width: int
    height: int

    @classmethod
    def for_camera(cls, K_ir: np.ndarray, ir_shape: tuple[int, int], baseline_m: float,
                   z_min_m: float = 0.3) -> "EmitterGrid":
        """The grid for an IR camera of intrinsics K_ir (3, 3) and image (height, width)
        with the emitter ``baseline_m`` from it: the camera's field of view, widened on
        both sides by the parallax at ``z_min_m``. Even sizes keep the cell edges on whole
        pixels of the emitter's axis."""
        f = float(K_ir[0, 0])
        pad = 2 * math.ceil(f * abs(baseline_m) / z_min_m / 2) + 8
        h, w = ir_shape
        return cls(f, int(w) + 2 * pad + (w % 2), int(h) + 16 + (h % 2))

    def cells(self, p_emitter: np.ndarray) -> np.ndarray:
        """Flat cell index (N,) int64 of points (N, 3) in the emitter's frame; -1 outside
        the grid or behind the emitter."""
        p = np.asarray(p_emitter, np.float64)
        z = p[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        return self._index(p[:, 0] / zs, p[:, 1] / zs, z > 1e-6)

    def cells_of_pixels(self, pix: np.ndarray, z_m: np.ndarray, K: np.ndarray, emitter_m: np.ndarray) -> np.ndarray:
        """Flat cell index (M,) int64 of what the centres of pixels ``pix`` (M, 2) (col, row)
        of a camera with intrinsics K (3, 3) see at depths z_m (M,), with the emitter at
        ``emitter_m`` (3,) in that camera's frame: :meth:`cells` of those points, in float32
        (it runs for every IR sample of every frame). The pixel's ray, not a model point's
        projection, says which cell lit what the pixel saw: a pose error moves the model
        point sideways by about the cell pitch, but the ray's depth only a little."""
        e = np.asarray(emitter_m, np.float32)
        z = np.asarray(z_m, np.float32)
        pix = np.asarray(pix, np.float32)
        x = (pix[:, 0] - np.float32(K[0, 2])) * (z / np.float32(K[0, 0])) - e[0]
        y = (pix[:, 1] - np.float32(K[1, 2])) * (z / np.float32(K[1, 1])) - e[1]
        ze = z - e[2]
        front = ze > 1e-6
        inv = np.float32(1.0) / np.where(front, ze, np.float32(1.0))
        return self._index(x * inv, y * inv, front)

    def _index(self, tx: np.ndarray, ty: np.ndarray, front: np.ndarray) -> np.ndarray:
        """Flat index (N,) int64 of the cells at tangents (tx, ty) (N,); -1 where not front
        or off the grid."""
        u = np.rint(tx * self.f_px + (self.width - 1) / 2).astype(np.int64)
        v = np.rint(ty * self.f_px + (self.height - 1) / 2).astype(np.int64)
        inside = front & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        return np.where(inside, v * self.width + u, -1)


def ray_depths(depth_m: np.ndarray, pix: np.ndarray, K_ir: np.ndarray, K_depth: np.ndarray,
               z_model_m: np.ndarray) -> np.ndarray:
    """The depth (M,) on the rays of IR pixels ``pix`` (M, 2) (col, row): the depth frame
    ``depth_m`` (H, W)'s reading on the same ray (the Kinect's IR and depth images share
    one camera: intrinsics K_ir, K_depth), else, where it has none, z_model_m (M,). The
    reading is of the surface the pixel saw; on the virtual Kinect it finds the emitter's
    cells better than the fused model's depth does (docs/reflectometry.md)."""
    h, w = depth_m.shape
    pix = np.asarray(pix, np.float32)
    sx, sy = np.float32(K_depth[0, 0] / K_ir[0, 0]), np.float32(K_depth[1, 1] / K_ir[1, 1])
    cd = np.rint((pix[:, 0] - np.float32(K_ir[0, 2])) * sx + np.float32(K_depth[0, 2])).astype(np.int32)
    rd = np.rint((pix[:, 1] - np.float32(K_ir[1, 2])) * sy + np.float32(K_depth[1, 2])).astype(np.int32)
    inside = (cd >= 0) & (cd < w) & (rd >= 0) & (rd < h)
    z = np.where(inside, depth_m[np.clip(rd, 0, h - 1), np.clip(cd, 0, w - 1)], 0)
    return np.where(z > 0, z, z_model_m).astype(np.float32)


@dataclass
class EmitterGain:
    """The measured map: gain (height, width) float32 > 0, relative (its mean over measured
    cells is 1; 1 in cells with fewer than MIN_SAMPLES sheet samples); n_samples
    (height, width) int32 the sheet samples per cell; f_px the grid's focal length."""

    gain: np.ndarray
    n_samples: np.ndarray
    f_px: float

    @property
    def grid(self) -> EmitterGrid:
        return EmitterGrid(self.f_px, self.gain.shape[1], self.gain.shape[0])

    @property
    def measured_share(self) -> float:
        return float(np.mean(self.n_samples >= MIN_SAMPLES))

    def at(self, cells: np.ndarray) -> np.ndarray:
        """The gain (N,) float32 in cells (N,) from :class:`EmitterGrid`; 1 off the grid (-1)."""
        return np.where(cells >= 0, self.gain.ravel()[np.maximum(cells, 0)], np.float32(1.0)).astype(np.float32)


class GainAccumulator:
    """Running per-cell sums of the sheet's s over views, in constant memory."""

    def __init__(self, grid: EmitterGrid):
        self.grid = grid
        self.sum = np.zeros(grid.width * grid.height, np.float64)
        self.n = np.zeros(grid.width * grid.height, np.int64)

    def add(self, cells: np.ndarray, s: np.ndarray) -> None:
        """cells (M,) int64 from :meth:`EmitterGrid.cells` and s (M,) of one view; samples
        off the grid (-1) or not finite are left out."""
        ok = (cells >= 0) & np.isfinite(s)
        size = self.sum.size
        self.sum += np.bincount(cells[ok], weights=s[ok], minlength=size)
        self.n += np.bincount(cells[ok], minlength=size)

    def finish(self) -> EmitterGain:
        measured = (self.n >= MIN_SAMPLES) & (self.sum > 0)
        if not measured.any():
            raise ValueError("emitter gain: no pattern cell has enough sheet samples; "
                             f"each needs {MIN_SAMPLES} (record more sheet views)")
        mean = np.where(measured, self.sum / np.maximum(self.n, 1), 0.0)
        gain = np.where(measured, mean / mean[measured].mean(), 1.0)
        shape = (self.grid.height, self.grid.width)
        return EmitterGain(gain.reshape(shape).astype(np.float32),
                           np.minimum(self.n, np.iinfo(np.int32).max).reshape(shape).astype(np.int32),
                           self.grid.f_px)
