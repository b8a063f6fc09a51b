"""Accuracy figures against ground truth, shared by tests, the report and `evaluate`."""
from __future__ import annotations

import itertools

import numpy as np


def align_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform (Kabsch/Umeyama without scale) mapping src to dst.

    src, dst: (M, 3). Returns (4, 4).
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    H = (src - mu_s).T @ (dst - mu_d)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mu_d - R @ mu_s
    return T


def ate_rmse_m(T_est: np.ndarray, T_gt: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error: RMSE of camera positions in metres.

    T_est, T_gt: (M, 4, 4) poses of the same frames. With ``align`` the estimate is first
    rigidly aligned to the truth (needed when the estimate lives in another frame, e.g.
    the first camera's when no board was seen).
    """
    p_est, p_gt = T_est[:, :3, 3], T_gt[:, :3, 3]
    if align and len(p_est) >= 3:
        A = align_rigid(p_est, p_gt)
        p_est = p_est @ A[:3, :3].T + A[:3, 3]
    return float(np.sqrt(np.mean(np.sum((p_est - p_gt) ** 2, axis=1))))


def board_symmetry(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """The quarter turn about the board's z that best maps estimated poses onto the truth.

    Four identical circles on a square leave the board frame defined only up to a
    multiple of 90 degrees about z (which circle is "circle 1" depends on where the scan
    starts), so comparisons against ground truth first remove that symmetry.
    T_est, T_gt: (M, 4, 4). Returns the (4, 4) rotation R_z(k * 90 deg) to apply on the left.
    """
    best, best_err = np.eye(4), np.inf
    for k in range(4):
        c, s_ = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
        R = np.eye(4)
        R[:2, :2] = [[c, -s_], [s_, c]]
        err = np.sum((np.einsum("ij,mj->mi", R[:3, :3], T_est[:, :3, 3]) - T_gt[:, :3, 3]) ** 2)
        if err < best_err:
            best, best_err = R, err
    return best


def best_label_matching(labels: np.ndarray, truth: np.ndarray, k_est: int, k_true: int) -> tuple[dict, float]:
    """The estimated-to-true cluster mapping that maximises agreement, and that agreement.

    labels, truth: (N,) ints. Exhaustive over assignments (k is small, at most ~8).
    Returns ({est: true}, fraction of points correctly labelled).
    """
    conf = np.zeros((k_est, k_true), np.int64)
    np.add.at(conf, (labels, truth), 1)
    best, best_map = -1, {}
    if k_est <= k_true:
        for perm in itertools.permutations(range(k_true), k_est):
            score = sum(conf[e, t] for e, t in enumerate(perm))
            if score > best:
                best, best_map = score, dict(enumerate(perm))
    else:
        for perm in itertools.permutations(range(k_est), k_true):
            score = sum(conf[e, t] for t, e in enumerate(perm))
            if score > best:
                best, best_map = score, {e: t for t, e in enumerate(perm)}
        # Surplus estimated clusters map to their majority true cluster.
        for e in range(k_est):
            best_map.setdefault(e, int(conf[e].argmax()))
        best = sum(conf[e, t] for e, t in best_map.items())
    return best_map, float(best) / max(1, len(labels))


def spread_label_oracle(points: np.ndarray, truth: np.ndarray, group: np.ndarray, seen: np.ndarray) -> float:
    """Label accuracy of an oracle that knows the truth where the data can tell it, and
    spreads it to the rest by nearness: what a labelling that fills the other regions from
    their neighbours alone can reach. Not a bound on every labelling: one that reads what
    the other regions' samples do show (a broad lobe's tail) can do better.

    points (N, 3); truth (N,) ints; group (N,) ints in [0, G) (the BRDF cut's leaves);
    seen (G,) bool, the groups whose samples can tell the materials apart. Points of seen
    groups are right; each other group takes the majority truth of the seen group whose
    centroid is nearest to its own. 0.0 when no group is seen.
    """
    P, t, g = np.asarray(points, np.float64), np.asarray(truth, np.int64), np.asarray(group, np.int64)
    seen = np.asarray(seen, bool)
    n_g, k = len(seen), int(t.max()) + 1 if len(t) else 1
    if not seen[g].any():
        return 0.0
    count = np.bincount(g, minlength=n_g).astype(np.float64)
    centre = np.stack([np.bincount(g, P[:, j], n_g) for j in range(3)], 1) / np.maximum(count, 1.0)[:, None]
    votes = np.zeros((n_g, k), np.int64)
    np.add.at(votes, (g, t), 1)
    majority = votes.argmax(1)
    src = np.flatnonzero(seen & (count > 0))
    pred = np.empty(n_g, np.int64)
    for s0 in range(0, n_g, 2048):
        c = centre[s0:s0 + 2048]
        near = ((c[:, None] - centre[src][None]) ** 2).sum(-1).argmin(1)
        pred[s0:s0 + 2048] = majority[src[near]]
    right = np.where(seen[g], True, pred[g] == t)
    return float(right.mean())


def relative_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|est - truth| / |truth| elementwise."""
    truth = np.asarray(truth, np.float64)
    return np.abs(np.asarray(est, np.float64) - truth) / np.maximum(np.abs(truth), 1e-12)
