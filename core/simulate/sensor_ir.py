"""The Kinect v1 IR camera lit by its own emitter (docs/architecture.md, "The IR sensor model").

The emitter's angular gain g is a speckle pattern fixed in the emitter's frame:
g = (t + 3.4) / 57.7 with t ~ Gamma(k = 1.6, theta = 2.8) per pattern cell (paper §6).
Received intensity x = g cos(theta_i) pi f_r(wi, wo) / d_e^2 with the true bistatic
geometry (emitter 7.5 cm from the camera); a white Lambertian sheet facing the sensor at
distance d gives x = g / d^2. Counts: ir = clip(round(bg + c x^gamma + noise), 0, 1023)
with gamma = 0.9, noise of variance read^2 + shot * (c x^gamma).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class IRModel:
    gamma_k: float = 1.6
    gamma_theta: float = 2.8
    t_shift: float = 3.4
    t_scale: float = 57.7
    response_gamma: float = 0.9
    background: float = 8.0      # counts with the emitter off
    gain_c: float = 700.0        # counts per unit x^gamma
    read_sigma: float = 1.0      # counts
    shot_factor: float = 0.5     # noise variance per count of signal
    bits: int = 10
    # the pattern's grid in the emitter frame (same orientation as the depth camera)
    pattern_width: int = 960
    pattern_height: int = 720
    pattern_f_px: float = 580.0

    def to_json(self) -> dict:
        return asdict(self)

    @property
    def pattern_K(self) -> np.ndarray:
        return np.array([[self.pattern_f_px, 0, (self.pattern_width - 1) / 2],
                         [0, self.pattern_f_px, (self.pattern_height - 1) / 2], [0, 0, 1]])

    def make_pattern(self, rng: np.random.Generator) -> np.ndarray:
        """The emitter gain g per pattern cell, (pattern_height, pattern_width) float32."""
        t = rng.gamma(self.gamma_k, self.gamma_theta, (self.pattern_height, self.pattern_width))
        return ((t + self.t_shift) / self.t_scale).astype(np.float32)

    def gain_at(self, pattern: np.ndarray, p_emitter: np.ndarray) -> np.ndarray:
        """g (N,) at points (N, 3) in the emitter frame (nearest cell; 0 outside the cone)."""
        K = self.pattern_K
        z = p_emitter[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = np.rint(K[0, 0] * p_emitter[:, 0] / zs + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * p_emitter[:, 1] / zs + K[1, 2]).astype(np.int64)
        H, W = pattern.shape
        inside = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        g = np.zeros(len(z), np.float64)
        g[inside] = pattern[v[inside], u[inside]]
        return g

    def counts(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Received intensities x (...) >= 0 -> 10-bit counts (...) uint16."""
        signal = self.gain_c * np.power(np.maximum(x, 0.0), self.response_gamma)
        sigma = np.sqrt(self.read_sigma ** 2 + self.shot_factor * signal)
        val = self.background + signal + sigma * rng.standard_normal(np.shape(x))
        return np.clip(np.rint(val), 0, (1 << self.bits) - 1).astype(np.uint16)

    def intensity_to_t(self, x: np.ndarray, d_m: np.ndarray) -> np.ndarray:
        """The paper's t = -3.4 + 57.7 d^2 x (for a white sheet facing the sensor)."""
        return -self.t_shift + self.t_scale * d_m ** 2 * x
