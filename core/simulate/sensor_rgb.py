"""The Kinect v1 RGB camera: exposure and white balance drifting slowly, sensor noise,
8-bit Bayer GRBG.

counts = clip(round(255 * gain_rgb(t) * L + noise)) sampled on the GRBG mosaic, with
L the linear radiance and gain_rgb(t) = exposure(t) * white_balance(t); the marker
calibration (paper §4.2) has to undo gain_rgb, which the ground truth records per frame.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..kinect.decode import mosaic_grbg


@dataclass
class RGBModel:
    exposure: float = 1.0          # set per scene so the white markers sit near white_level
    white_level: float = 0.4       # fraction of full scale for the white circles
    exposure_drift: float = 0.12   # relative amplitude
    exposure_period_s: float = 17.0
    wb_drift: float = 0.05
    wb_periods_s: tuple = (23.0, 29.0)
    read_sigma: float = 0.8        # counts
    shot_factor: float = 0.25      # noise variance per count of signal
    phases: tuple = (0.0, 0.0, 0.0)

    def to_json(self) -> dict:
        return asdict(self)

    def gain(self, t: float) -> np.ndarray:
        """gain_rgb(t) (3,): counts / 255 per unit linear radiance."""
        e = self.exposure * (1.0 + self.exposure_drift * np.sin(2 * np.pi * t / self.exposure_period_s + self.phases[0]))
        wr = 1.0 + self.wb_drift * np.sin(2 * np.pi * t / self.wb_periods_s[0] + self.phases[1])
        wb = 1.0 + self.wb_drift * np.sin(2 * np.pi * t / self.wb_periods_s[1] + self.phases[2])
        return e * np.array([wr, 1.0, wb])

    def mosaic(self, radiance: np.ndarray, gain: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Linear radiance (H, W, 3) -> noisy 8-bit GRBG mosaic (H, W) uint8."""
        signal = 255.0 * mosaic_grbg(radiance * gain)
        sigma = np.sqrt(self.read_sigma ** 2 + self.shot_factor * np.maximum(signal, 0.0))
        return np.clip(np.rint(signal + sigma * rng.standard_normal(signal.shape)), 0, 255).astype(np.uint8)
