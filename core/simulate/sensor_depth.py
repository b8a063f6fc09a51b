"""The Kinect v1 depth sensor: 11-bit disparity with its quantisation, noise growing
with z^2 and holes.

Noise (Khoshelham & Elberink 2012): sigma_z = sigma_1m * z^2 with sigma_1m = 1.4 mm,
measured on the quantised output. Disparity d relates to depth by z = 1 / (a d + b), so
sigma_z = |a| z^2 sigma_d: a constant sigma_d in disparity units. The rounding to whole
disparities already contributes 1/12 unit^2, so the continuous noise added before
rounding has variance sigma_d^2 - 1/12.
Holes (2047): where the emitter cannot see the point (its shadow), at grazing view
angles (dropout ramping up between two angles), randomly on surfaces with a weak IR
return (``quality`` < 1, e.g. the mirror ball, whose noise also grows as 1/sqrt(quality)).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..calib.depth import metres_to_disparity
from ..kinect.decode import DEPTH_NO_VALUE


@dataclass
class DepthModel:
    sigma_1m_m: float = 1.4e-3
    grazing_deg: tuple = (70.0, 84.0)   # dropout probability ramps 0 -> 1 between these
    weak_return_dropout: float = 0.5     # dropout probability at quality 0

    def to_json(self) -> dict:
        return asdict(self)

    def sigma_disparity(self, depth_meta: dict) -> float:
        return self.sigma_1m_m / abs(float(depth_meta["disparity_to_depth"]["a"]))

    def raw(self, z_m: np.ndarray, valid: np.ndarray, cos_view: np.ndarray, quality: np.ndarray,
            depth_meta: dict, rng: np.random.Generator) -> np.ndarray:
        """Raw disparities (N,) uint16 for true depths z_m (N,) along the optical axis.

        valid: a surface is there and the emitter lights it; cos_view: |cos| between the
        view ray and the surface normal; quality: IR return strength in (0, 1].
        """
        a, b = float(depth_meta["disparity_to_depth"]["a"]), float(depth_meta["disparity_to_depth"]["b"])
        n = len(z_m)
        zs = np.where(valid, z_m, 1.0)
        sig_total = self.sigma_disparity(depth_meta) / np.sqrt(np.clip(quality, 1e-3, 1.0))
        sig_cont = np.sqrt(np.maximum(sig_total ** 2 - 1.0 / 12.0, 0.0))
        disparity = (1.0 / zs - b) / a + sig_cont * rng.standard_normal(n, dtype=np.float32)
        denom = a * disparity + b
        z_noisy = np.where(valid & (denom > 0), 1.0 / np.where(denom > 0, denom, 1.0), 0.0)
        g0, g1 = self.grazing_deg
        p_drop = self.weak_return_dropout * (1.0 - np.clip(quality, 0.0, 1.0))
        steep = cos_view < np.cos(np.radians(g0))  # only these need the angle
        theta = np.degrees(np.arccos(np.clip(cos_view[steep], 0.0, 1.0)))
        p_graze = np.clip((theta - g0) / (g1 - g0), 0.0, 1.0)
        p_drop = np.broadcast_to(p_drop, (n,)).copy()
        p_drop[steep] = 1.0 - (1.0 - p_graze) * (1.0 - p_drop[steep])
        z_noisy[rng.random(n, dtype=np.float32) < p_drop] = 0.0
        out = metres_to_disparity(z_noisy, depth_meta)
        out[~valid] = DEPTH_NO_VALUE
        return out
