"""rho_s per cluster (paper eq. 7-8): closed-form least squares from running sums.

Each sample j of a point i in cluster k gives y = L - D rho_d = S rho_s (D rho_d being
the pass's fixed diffuse prediction). Two estimates of rho_s per cluster and channel:

- "pooled", the paper's eq. 8: rho_s = sum S y / sum S^2 over the cluster's samples.
  It trusts rho_d: where S has nearly the shape of D (a broad lobe), a 1 % bias of rho_d
  becomes about 10 % of rho_s.
- "within": rho_d left free per point (the joint least squares of eq. 7 with one rho_d
  per point and one rho_s per cluster, rho_d eliminated): rho_s = sum_i cov_i(S, y) /
  sum_i var_i(S), from how each point's radiance changes with the view. A per-point
  constant, so any error of rho_d, cancels; points seen once add nothing.

The sums: per cluster sy, ss, yy and the count (K * 3 * 3 floats), and per point the
weight, S, y, S y and S^2 sums (N * 15 float64: 12 MB at 100,000 points), whatever the
number of frames. rho_s is clamped to the physical range [0, RHO_S_MAX] (a Ward lobe with
rho_s above 1 reflects more than it receives); clamped channels are counted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RHO_S_MAX = 1.0
ESTIMATORS = ("within", "pooled")
# Slots of the per-point sums (N, 5, 3): w, w S, w y, w S y, w S^2.
PW, PS, PY, PSY, PSS = range(5)
# "within" needs points seen at least twice: a cluster with fewer takes "pooled".
MIN_WITHIN_POINTS = 30


@dataclass
class RhoSSums:
    """Per cluster sy, ss, yy (K, 3) float64 and count (K,) int64 samples; per point
    point_sums (N, 5, 3) float64: the sums of w, w S, w y, w S y and w S^2 (slots PW .. PSS)."""

    sy: np.ndarray
    ss: np.ndarray
    yy: np.ndarray
    count: np.ndarray
    point_sums: np.ndarray

    @classmethod
    def empty(cls, k: int, n_points: int) -> "RhoSSums":
        z = np.zeros((k, 3))
        return cls(z.copy(), z.copy(), z.copy(), np.zeros(k, np.int64), np.zeros((n_points, 5, 3)))

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """The sums by field name (a checkpoint's arrays; ``RhoSSums(**arrays)`` restores them)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def add(self, cluster: np.ndarray, points: np.ndarray, S: np.ndarray, y: np.ndarray,
            w: np.ndarray | None = None) -> None:
        """cluster (M,) int, points (M,) int their point indices, each at most once (one
        frame's samples), S (M, 3) specular integrals, y (M, 3) = L - D rho_d, w (M, 3)
        optional sample weights in [0, 1] (:func:`biweight`)."""
        if len(np.unique(points)) != len(points):
            raise ValueError("RhoSSums.add: a point appears twice in one call; add one frame's samples at a time")
        k = self.count.shape[0]
        w = np.ones_like(S, np.float64) if w is None else w
        wS, wy = w * S, w * y
        for name, v in (("sy", wS * y), ("ss", wS * S), ("yy", wy * y)):
            acc = getattr(self, name)
            for c in range(3):
                acc[:, c] += np.bincount(cluster, v[:, c], minlength=k)
        self.count += np.bincount(cluster, minlength=k)
        self.point_sums[points] += np.stack([w, wS, wy, wS * y, wS * S], 1)

    def within(self, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The within-point sums per cluster from point labels (N,): cov (K, 3) = sum_i
        cov_i(S, y), var (K, 3) = sum_i var_i(S) (both times the weights), and the points
        seen at least twice (K,) int64 (whose weights sum to more than one sample's)."""
        k = self.count.shape[0]
        p = self.point_sums
        pw = p[:, PW]
        inv = np.where(pw > 0, 1.0 / np.where(pw > 0, pw, 1.0), 0.0)
        cov_i = p[:, PSY] - p[:, PS] * p[:, PY] * inv
        var_i = np.maximum(p[:, PSS] - p[:, PS] * p[:, PS] * inv, 0.0)
        cov = np.stack([np.bincount(labels, cov_i[:, c], minlength=k) for c in range(3)], 1)
        var = np.stack([np.bincount(labels, var_i[:, c], minlength=k) for c in range(3)], 1)
        multi = np.bincount(labels, (pw[:, 0] > 1.0).astype(np.float64), minlength=k).astype(np.int64)
        return cov, var, multi

    def solve(self, estimator: str = "within", labels: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """rho_s (K, 3) float32, rms residual (K,) float32 (of y - S rho_s over the samples),
        n_clamped (K,) int32 channels clamped, and within (K,) bool: the clusters whose
        rho_s is the "within" estimate (the others, with fewer than MIN_WITHIN_POINTS
        points seen twice, or with estimator "pooled", are eq. 8's)."""
        if estimator not in ESTIMATORS:
            raise ValueError(f"rho_s estimator {estimator!r}: must be one of {ESTIMATORS}")
        raw = np.where(self.ss > 0, self.sy / np.where(self.ss > 0, self.ss, 1.0), 0.0)
        used = np.zeros(len(raw), bool)
        if estimator == "within":
            if labels is None:
                raise ValueError("rho_s estimator 'within' needs the points' cluster labels")
            cov, var, multi = self.within(labels)
            used = (multi >= MIN_WITHIN_POINTS) & np.all(var > 0, 1)
            raw = np.where(used[:, None], cov / np.where(var > 0, var, 1.0), raw)
        rho = np.clip(raw, 0.0, RHO_S_MAX)
        clamped = ((raw < 0) | (raw > RHO_S_MAX)) & (self.ss > 0)
        # sum (y - S rho)^2 from the sums, without the samples.
        sq = np.maximum(self.yy - 2 * rho * self.sy + rho * rho * self.ss, 0.0).sum(1)
        rms = np.sqrt(sq / np.maximum(3 * self.count, 1))
        return rho.astype(np.float32), rms.astype(np.float32), clamped.sum(1).astype(np.int32), used


def standard_error(sums: RhoSSums, rho: np.ndarray, within: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """The standard error (K, 3) float32 of each cluster's rho_s (K, 3) as :meth:`RhoSSums.solve`
    gave it (``within`` (K,) bool its estimator per cluster, ``labels`` (N,) the points'
    clusters; None: every cluster pooled): the residual variance per unit of sample weight
    over the curvature of the fit, sum_i var_i(S) for "within" (its residuals taken about each
    point's own mean, one degree of freedom per point seen), sum S^2 for "pooled". A cluster
    whose S hardly changes between the views that saw it has a large error, whatever its
    residual: its frames cannot tell rho_s from rho_d. inf where nothing determines it.
    """
    k = sums.count.shape[0]
    rho = np.asarray(rho, np.float64)
    resid = np.maximum(sums.yy - 2 * rho * sums.sy + rho * rho * sums.ss, 0.0)
    curv = sums.ss
    dof = np.repeat(sums.count[:, None] - 1.0, 3, 1)
    if labels is not None and np.any(within):
        cov, var, _ = sums.within(labels)
        p = sums.point_sums
        pw = p[:, PW]
        inv = np.where(pw > 0, 1.0 / np.where(pw > 0, pw, 1.0), 0.0)
        # sum_i of sum_j w (y - mean_i y)^2: the pooled yy less each point's mean part
        between = np.stack([np.bincount(labels, (p[:, PY] * p[:, PY] * inv)[:, c], minlength=k) for c in range(3)], 1)
        n_pts = np.stack([np.bincount(labels, (pw[:, c] > 0).astype(np.float64), minlength=k) for c in range(3)], 1)
        w_sum = np.stack([np.bincount(labels, pw[:, c], minlength=k) for c in range(3)], 1)
        rw = np.maximum(sums.yy - between - 2 * rho * cov + rho * rho * var, 0.0)
        resid = np.where(within[:, None], rw, resid)
        curv = np.where(within[:, None], var, curv)
        dof = np.where(within[:, None], w_sum - n_pts - 1.0, dof)
    ok = (curv > 0) & (dof > 0)
    se = np.sqrt(resid / np.where(ok, dof, 1.0) / np.where(ok, curv, 1.0))
    return np.where(ok, se, np.inf).astype(np.float32)


def biweight(residual: np.ndarray, predicted: np.ndarray, k: float) -> np.ndarray:
    """Tukey's biweight of each sample's residual relative to its predicted radiance,
    (M, 3) each -> (M, 3) in [0, 1]: 0 where |residual| >= k * predicted.

    Samples the model cannot explain, chiefly the sharp highlights of points labelled
    into a broad-lobe cluster, then stop pulling that cluster's rho_s up; the noise of
    the rest is roughly proportional to the signal, hence the relative scale.
    """
    u = residual / np.maximum(k * predicted, 1e-12)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
