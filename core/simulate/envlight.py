"""Environment lighting integrals for the RGB render (paper eq. 2 with eq. 1).

Diffuse: D(n) = 1/pi * sum_j L_j max(0, n . w_j) dOmega_j, summed exactly over a
solid-angle-averaged copy of the map and tabulated over normals (it is smooth).
Specular: S(n, wo; alpha) = integral of L(wi) f_ward cos(theta_i) dwi, estimated per
point without bias by multiple importance sampling (balance heuristic): half the
samples follow the Ward lobe (``reflectance.sample_ward``), half the map's brightness
(texels drawn by luminance x solid angle, uniform within the texel), so narrow lobes
and small bright lights both converge in a few dozen samples. The map is read as
piecewise constant per texel, exactly what groundtruth/environment.exr holds.
Independent of ``core/shading`` by design.
"""
from __future__ import annotations

import numpy as np

from . import environment as envmod
from .reflectance import dot, normalize, sample_ward, ward


def for_environment(name: str) -> "EnvLighting":
    """The lighting of a named environment (cached alongside the map)."""
    if name not in _CACHE:
        _CACHE[name] = EnvLighting(envmod.make(name))
    return _CACHE[name]


_CACHE: dict[str, "EnvLighting"] = {}


class EnvLighting:
    """Precomputed lighting of one environment map (H, 2H, 3) in the board frame."""

    def __init__(self, radiance: np.ndarray, diffuse_height: int = 64, specular_samples: int = 32):
        self.radiance = np.asarray(radiance, np.float32)
        H = self.radiance.shape[0]
        if self.radiance.shape != (H, 2 * H, 3):
            raise ValueError(f"environment must be (H, 2H, 3), got {self.radiance.shape}")
        if specular_samples < 2 or specular_samples % 2:
            raise ValueError(f"specular_samples must be even and >= 2, got {specular_samples}")
        self.samples = specular_samples
        self._flat = self.radiance.reshape(-1, 3)
        sr = envmod.pixel_solid_angles(H, 2 * H).reshape(-1)
        lum = self._flat @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        # mostly by brightness, a little by area so every texel can be drawn
        w = 0.9 * lum * sr / max(float((lum * sr).sum()), 1e-30) + 0.1 * sr / sr.sum()
        self._texel_p = w / w.sum()
        self._cdf = np.cumsum(self._texel_p)
        self._texel_sr = sr
        self.diffuse_table = self._diffuse_table(diffuse_height)

    def _diffuse_table(self, height: int) -> np.ndarray:
        src = self.radiance
        while src.shape[0] > height and src.shape[0] % 2 == 0:
            src = envmod.downsample(src)
        w = envmod.pixel_directions(*src.shape[:2]).reshape(-1, 3).astype(np.float32)
        weighted = (src.reshape(-1, 3) * envmod.pixel_solid_angles(*src.shape[:2]).reshape(-1, 1) / np.pi)
        n = envmod.pixel_directions(height, 2 * height).reshape(-1, 3).astype(np.float32)
        table = np.empty((n.shape[0], 3), np.float32)
        for k in range(0, n.shape[0], 1024):  # blocks keep the cosine matrix small
            table[k:k + 1024] = np.clip(n[k:k + 1024] @ w.T, 0.0, None) @ weighted.astype(np.float32)
        return table.reshape(height, 2 * height, 3)

    def background(self, d: np.ndarray) -> np.ndarray:
        """Radiance seen along directions d (..., 3) (bilinear, for what the camera sees)."""
        return envmod.lookup(self.radiance, d)

    def diffuse(self, n: np.ndarray) -> np.ndarray:
        """D(n) for unit normals (..., 3) -> (..., 3)."""
        return envmod.lookup(self.diffuse_table, n)

    def _texel(self, d: np.ndarray) -> np.ndarray:
        H = self.radiance.shape[0]
        row, col = envmod.direction_to_pixel(d, H, 2 * H)
        return np.minimum(row.astype(np.int64), H - 1) * (2 * H) + (col.astype(np.int64) % (2 * H))

    def _sample_texels(self, u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Directions (..., 3) drawn by texel probability (u), uniform in solid angle inside it (v, w)."""
        H = self.radiance.shape[0]
        W = 2 * H
        k = np.minimum(np.searchsorted(self._cdf, u * self._cdf[-1]), len(self._cdf) - 1)
        row, col = k // W, k % W
        c0, c1 = np.cos(row * np.pi / H), np.cos((row + 1) * np.pi / H)
        cz = c0 + (c1 - c0) * v
        az = -np.pi + (col + w) * (2 * np.pi / W)
        sz = np.sqrt(np.clip(1 - cz * cz, 0, 1))
        return np.stack([sz * np.cos(az), sz * np.sin(az), cz], -1), k

    def specular(self, n: np.ndarray, wo: np.ndarray, alpha: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """S(n, wo; alpha) per point: n, wo (N, 3) unit, alpha (N,) -> (N, 3).

        Stratified samples with a random shift per point, half per strategy.
        """
        N, half = n.shape[0], self.samples // 2
        if N == 0:
            return np.zeros((0, 3))
        grid = (np.arange(half) + 0.5) / half
        j = rng.random((N, 5))
        u1 = 1.0 - ((grid[None, :] + j[:, :1] / half) % 1.0)  # in (0, 1]
        u2 = (np.arange(half)[None, :] * 0.618034 + j[:, 1:2]) % 1.0
        alpha = np.asarray(alpha, np.float64)
        count_b = count_l = float(half)
        # lobe samples
        wi_b, weight_b, pdf_b = sample_ward(alpha, n, wo, u1, u2)
        ok = weight_b > 0
        kb = self._texel(wi_b[ok])
        pdf_l_of_b = self._texel_p[kb] / self._texel_sr[kb]
        pb = pdf_b[ok]
        out = np.zeros((N, 3))
        contrib = (weight_b[ok] * pb / (count_b * pb + count_l * pdf_l_of_b))[:, None] * self._flat[kb]
        np.add.at(out, np.nonzero(ok)[0], contrib)
        # light samples
        ul = (grid[None, :] + j[:, 2:3] / half) % 1.0
        wi_l, kl = self._sample_texels(ul, rng.random((N, half)), rng.random((N, half)))
        n_, wo_ = np.broadcast_to(n[:, None], wi_l.shape), np.broadcast_to(wo[:, None], wi_l.shape)
        a_ = np.broadcast_to(alpha[:, None], wi_l.shape[:2])
        ci = dot(n_, wi_l)
        f = ward(a_, n_, wi_l, wo_)
        pdf_l = self._texel_p[kl] / self._texel_sr[kl]
        h = normalize(wi_l + wo_)
        ch = np.clip(dot(n_, h), 1e-9, 1.0)
        oh = np.clip(dot(wo_, h), 1e-9, None)
        pdf_b_of_l = np.exp(-(1 - ch * ch) / (ch * ch) / a_ ** 2) / (np.pi * a_ ** 2 * ch ** 3) / (4 * oh)
        wl = np.where(ci > 0, f * ci / (count_b * pdf_b_of_l + count_l * pdf_l), 0.0)
        out += np.einsum("ns,nsc->nc", wl, self._flat[kl])
        return out
