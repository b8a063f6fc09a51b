"""Cluster labels from the RGB frames where the IR samples could not tell (an extension of §5.2).

The IR labels of points whose BRDF-cut nodes never saw a half vector near their normal are
guesses from their neighbours (docs/reflectometry.md). The environment's lamps put
highlights elsewhere on the object, so the albedo phase's frames can tell such points apart.
For each point i and cluster k, over the point's samples j (y_j = L_j - D_i rho_d_i, the
specular residual, and S_jk = S(n_i, wo_j; alpha_k)):

    E_ik = sum_j sum_c ((y_jc - ybar_ic) - rho_s_kc (S_jkc - Sbar_ikc))^2

is the residual of cluster k's lobe with each point's constant left out, as the within-point
rho_s estimate leaves it (:mod:`.rho_s`): an error of rho_d is a constant per point and would
otherwise read as a broad lobe. A point takes the argmin cluster where the second best's E
is larger by more than ``margin`` (relative) and it was seen ``min_seen`` times or more; the
rest keep their IR label. Each E first gains the least noise its samples can have, an 8-bit
code's rounding: a point whose samples every lobe explains to that level has nothing to
choose by. Alpha stays the IR fit's: the reliable nodes it comes from are
mostly the points whose IR label was already right.

Memory: per point the weight, y and y^2 sums (N, 7), and per cluster and point the S, S y and
S^2 sums (K, N, 3, 3), all float64: 35 MB at 100,000 points and four clusters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The variance of an 8-bit code's rounding, in units of the linear range.
CODE_VAR = (1.0 / 255.0) ** 2 / 12.0


@dataclass
class LabelSums:
    """w (N,) samples per point; y, yy (N, 3) the sums of y and y^2; S, Sy, SS (K, N, 3) the
    sums of each cluster's S, S y and S^2."""

    w: np.ndarray
    y: np.ndarray
    yy: np.ndarray
    S: np.ndarray
    Sy: np.ndarray
    SS: np.ndarray

    @classmethod
    def empty(cls, k: int, n_points: int) -> "LabelSums":
        z3, zk = np.zeros((n_points, 3)), np.zeros((k, n_points, 3))
        return cls(np.zeros(n_points), z3.copy(), z3.copy(), zk.copy(), zk.copy(), zk.copy())

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """The sums by field name (a checkpoint's arrays; ``LabelSums(**arrays)`` restores them)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def add(self, points: np.ndarray, y: np.ndarray, S: np.ndarray) -> None:
        """One frame's samples: points (M,) distinct indices, y (M, 3), S (K, M, 3) every
        cluster's specular integral at each sample."""
        if len(np.unique(points)) != len(points):
            raise ValueError("LabelSums.add: a point appears twice in one call; add one frame's samples at a time")
        y = np.asarray(y, np.float64)
        S = np.asarray(S, np.float64)
        self.w[points] += 1.0
        self.y[points] += y
        self.yy[points] += y * y
        self.S[:, points] += S
        self.Sy[:, points] += S * y[None]
        self.SS[:, points] += S * S

    def costs(self, rho_s: np.ndarray) -> np.ndarray:
        """E (K, N): each cluster's within-point residual at its rho_s (K, 3) (module doc)."""
        inv = np.where(self.w > 0, 1.0 / np.maximum(self.w, 1.0), 0.0)[None, :, None]
        r = np.asarray(rho_s, np.float64)[:, None, :]
        c_yy = self.yy[None] - self.y[None] ** 2 * inv
        c_sy = self.Sy - self.S * self.y[None] * inv
        c_ss = self.SS - self.S ** 2 * inv
        return np.maximum(c_yy - 2.0 * r * c_sy + r * r * c_ss, 0.0).sum(-1)


def relabel(labels: np.ndarray, costs: np.ndarray, seen: np.ndarray, margin: float,
            min_seen: int = 3) -> np.ndarray:
    """New labels (N,) int32: the argmin of costs (K, N) where the runner-up's cost is more
    than (1 + margin) times the best's, each with its samples' rounding noise added (seen
    (N,) samples per point, three channels each), and seen >= min_seen; else ``labels`` (N,)."""
    if margin <= 0:
        raise ValueError(f"relabel: margin={margin} must be > 0")
    seen = np.asarray(seen, np.float64)
    c = np.asarray(costs, np.float64) + 3.0 * CODE_VAR * seen
    if c.shape[0] < 2:
        return np.asarray(labels, np.int32).copy()
    two = np.partition(c, 1, axis=0)[:2]
    sure = (two[1] > (1.0 + margin) * two[0]) & (seen >= min_seen)
    return np.where(sure, c.argmin(0), labels).astype(np.int32)


def labels_in_use(refl, alb) -> np.ndarray:
    """The labels (N,) the asset's rho_s is for: the albedo stage's when it relabelled from the
    RGB frames (``AlbedoResult.labels`` not empty), else the reflectance stage's."""
    got = None if alb is None else getattr(alb, "labels", None)
    if got is not None and len(got):
        return np.asarray(got, np.int32)
    return np.asarray(refl.labels, np.int32)
