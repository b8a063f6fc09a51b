"""rho_s per cluster (paper eq. 7-8): closed-form least squares from running sums.

With rho_d fixed, each sample j of a point i in cluster k gives y = L - D rho_d = S rho_s,
so per cluster and channel rho_s = sum S y / sum S^2. Only those sums are kept, plus
sum y^2 and the sample count for the residual, in K * 3 * 3 floats whatever the number
of frames. rho_s is clamped to the physical range [0, RHO_S_MAX] (a Ward lobe with
rho_s above 1 reflects more than it receives); clamped channels are counted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RHO_S_MAX = 1.0


@dataclass
class RhoSSums:
    """sy, ss, yy (K, 3) float64 running sums; count (K,) int64 samples."""

    sy: np.ndarray
    ss: np.ndarray
    yy: np.ndarray
    count: np.ndarray

    @classmethod
    def empty(cls, k: int) -> "RhoSSums":
        z = np.zeros((k, 3))
        return cls(z.copy(), z.copy(), z.copy(), np.zeros(k, np.int64))

    def add(self, cluster: np.ndarray, S: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> None:
        """cluster (M,) int, S (M, 3) specular integrals, y (M, 3) = L - D rho_d, w (M, 3)
        optional sample weights in [0, 1] (:func:`biweight`)."""
        k = self.count.shape[0]
        wS = S if w is None else w * S
        for name, v in (("sy", wS * y), ("ss", wS * S), ("yy", y * y if w is None else w * y * y)):
            acc = getattr(self, name)
            for c in range(3):
                acc[:, c] += np.bincount(cluster, v[:, c], minlength=k)
        self.count += np.bincount(cluster, minlength=k)

    def solve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rho_s (K, 3) float32, rms residual (K,) float32, n_clamped (K,) int32 channels clamped."""
        raw = np.where(self.ss > 0, self.sy / np.where(self.ss > 0, self.ss, 1.0), 0.0)
        rho = np.clip(raw, 0.0, RHO_S_MAX)
        clamped = ((raw < 0) | (raw > RHO_S_MAX)) & (self.ss > 0)
        # sum (y - S rho)^2 from the sums, without the samples.
        sq = np.maximum(self.yy - 2 * rho * self.sy + rho * rho * self.ss, 0.0).sum(1)
        rms = np.sqrt(sq / np.maximum(3 * self.count, 1))
        return rho.astype(np.float32), rms.astype(np.float32), clamped.sum(1).astype(np.int32)


def biweight(residual: np.ndarray, predicted: np.ndarray, k: float) -> np.ndarray:
    """Tukey's biweight of each sample's residual relative to its predicted radiance,
    (M, 3) each -> (M, 3) in [0, 1]: 0 where |residual| >= k * predicted.

    Samples the model cannot explain, chiefly the sharp highlights of points labelled
    into a broad-lobe cluster, then stop pulling that cluster's rho_s up; the noise of
    the rest is roughly proportional to the signal, hence the relative scale.
    """
    u = residual / np.maximum(k * predicted, 1e-12)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
