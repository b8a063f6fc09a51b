"""Environment lighting integrals for the RGB render (paper eq. 2 with eq. 1).

Diffuse: D(n) = 1/pi * sum_j L_j max(0, n . w_j) dOmega_j, summed exactly over a
solid-angle-averaged copy of the map and tabulated over normals (it is smooth).
Specular: S(n, wo; alpha) = integral of L(wi) f_ward cos(theta_i) dwi by importance
sampling the Ward lobe (``reflectance.sample_ward``) with stratified samples, each
reading a pre-averaged level of the map whose texels match its footprint (filtered
importance sampling), so a few dozen samples give a low-noise, nearly unbiased value.
Independent of ``core/shading`` by design.
"""
from __future__ import annotations

import numpy as np

from . import environment as envmod
from .reflectance import sample_ward


class EnvLighting:
    """Precomputed lighting of one environment map (H, 2H, 3) in the board frame."""

    def __init__(self, radiance: np.ndarray, diffuse_height: int = 64, specular_samples: int = 32):
        self.radiance = np.asarray(radiance, np.float32)
        H = self.radiance.shape[0]
        if self.radiance.shape != (H, 2 * H, 3) or H & (H - 1):
            raise ValueError(f"environment must be (H, 2H, 3) with H a power of two, got {self.radiance.shape}")
        self.levels = [self.radiance]
        while self.levels[-1].shape[0] > 4:
            self.levels.append(envmod.downsample(self.levels[-1]))
        # all levels in one flat array so a sample at any level is one gather
        self._atlas = np.concatenate([l.reshape(-1, 3) for l in self.levels])
        sizes = [l.shape[0] * l.shape[1] for l in self.levels]
        self._offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._height = np.array([l.shape[0] for l in self.levels], np.int64)
        self.texel_sr = 4.0 * np.pi / (H * 2 * H)  # mean texel solid angle of level 0
        self.samples = specular_samples
        self.diffuse_table = self._diffuse_table(diffuse_height)

    def _diffuse_table(self, height: int) -> np.ndarray:
        src = self.radiance
        while src.shape[0] > height:
            src = envmod.downsample(src)
        w = envmod.pixel_directions(*src.shape[:2]).reshape(-1, 3).astype(np.float32)
        weighted = (src.reshape(-1, 3) * envmod.pixel_solid_angles(*src.shape[:2]).reshape(-1, 1) / np.pi)
        n = envmod.pixel_directions(height, 2 * height).reshape(-1, 3).astype(np.float32)
        table = np.empty((n.shape[0], 3), np.float32)
        for k in range(0, n.shape[0], 1024):  # blocks keep the cosine matrix small
            table[k:k + 1024] = np.clip(n[k:k + 1024] @ w.T, 0.0, None) @ weighted.astype(np.float32)
        return table.reshape(height, 2 * height, 3)

    def background(self, d: np.ndarray) -> np.ndarray:
        """Radiance seen along directions d (..., 3)."""
        return envmod.lookup(self.radiance, d)

    def diffuse(self, n: np.ndarray) -> np.ndarray:
        """D(n) for unit normals (..., 3) -> (..., 3)."""
        return envmod.lookup(self.diffuse_table, n)

    def _bilinear(self, row0: np.ndarray, col0: np.ndarray, lev: np.ndarray) -> np.ndarray:
        """Bilinear read of level ``lev`` (N,) int at level-0 coordinates (row0, col0)."""
        H = self._height[lev]
        W = 2 * H
        scale = self._height[0] / H
        r = np.clip(row0 / scale - 0.5, 0.0, H - 1.0)
        c = col0 / scale - 0.5
        r0 = np.minimum(r.astype(np.int64), H - 2)
        c0 = np.floor(c).astype(np.int64)
        fr, fc = (r - r0)[:, None], (c - c0)[:, None]
        c0 %= W
        c1 = (c0 + 1) % W
        top = self._offset[lev] + r0 * W
        idx = np.stack([top + c0, top + c1, top + W + c0, top + W + c1])
        t00, t01, t10, t11 = np.take(self._atlas, idx, axis=0)  # np.take: much faster than a[idx]
        return (t00 * (1 - fc) + t01 * fc) * (1 - fr) + (t10 * (1 - fc) + t11 * fc) * fr

    def _filtered(self, d: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Radiance along d (N, 3) averaged over about 4^level texels, trilinear in level."""
        level = np.clip(level, 0.0, len(self.levels) - 1.0)
        l0 = np.minimum(np.floor(level).astype(np.int64), len(self.levels) - 2)
        f = (level - l0)[:, None]
        row, col = envmod.direction_to_pixel(d, self._height[0], 2 * self._height[0])
        return self._bilinear(row, col, l0) * (1 - f) + self._bilinear(row, col, l0 + 1) * f

    def specular(self, n: np.ndarray, wo: np.ndarray, alpha: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """S(n, wo; alpha) per point: n, wo (N, 3) unit, alpha (N,) -> (N, 3).

        Stratified samples (a 4 x S/4 grid) with a random shift per point.
        """
        N, S = n.shape[0], self.samples
        if N == 0:
            return np.zeros((0, 3))
        su, sv = 4, S // 4
        g1 = (np.arange(S) % su) / su
        g2 = (np.arange(S) // su) / sv
        jitter = rng.random((N, 2))
        u1 = 1.0 - ((g1[None, :] + jitter[:, :1] / su) % 1.0)  # in (0, 1]
        u2 = (g2[None, :] + jitter[:, 1:] / sv) % 1.0
        wi, weight, pdf = sample_ward(alpha, n, wo, u1, u2)
        ok = weight > 0
        footprint = 1.0 / (S * np.maximum(pdf[ok], 1e-12))
        level = 0.5 * np.log2(np.maximum(footprint / self.texel_sr, 1.0))
        L = np.zeros(wi.shape)
        L[ok] = self._filtered(wi[ok], level)
        return (L * weight[..., None]).sum(1) / S
