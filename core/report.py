"""report.json: timings, frame counts, dropped frames and accuracy against ground truth."""
from __future__ import annotations

import platform
import time

import numpy as np

from . import accuracy
from .appearance.rgb_labels import labels_in_use

# Targets the issues set, shown beside each figure.
TARGETS = {
    "ate_m": ("<=", 0.005), "surface_mean_m": ("<=", 0.002),
    "board_frame_err_m": ("<=", 0.002), "board_frame_err_deg": ("<=", 0.5),
    "ball_center_err_m": ("<=", 0.001), "ball_radius_rel_err": ("<=", 0.01), "environment_rel_rmse": ("<=", 0.10),
    "label_accuracy": (">=", 0.95), "alpha_rel_err_max": ("<=", 0.05),
    "rho_d_rmse_max": ("<=", 0.03), "rho_s_rel_err_max": ("<=", 0.15),
    "ir_gamma_err": ("<=", 0.03), "ir_background_err": ("<=", 1.0),
}


def build(sess, src, missing: dict, failed: str | None, total_s: float) -> dict:
    """The report of one session run. Accuracy is added when ``src`` has ground truth."""
    rep = {
        "ok": failed is None and not missing,
        "failed": failed,
        "missing_stages": missing,
        "stages_done": list(sess.done),
        "timings_s": dict(sess.timings_s),
        "total_s": total_s,
        "warnings": {k: v for k, v in sess.warnings.items() if v},
        "frames": frame_counts(src),
        "machine": {"python": platform.python_version(), "node": platform.node(),
                    "processor": platform.processor() or platform.machine()},
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    gt = getattr(src, "groundtruth", None)
    if gt is not None:
        rep["accuracy"] = accuracy_figures(sess.results, gt, src.meta)
    return rep


def frame_counts(src) -> dict:
    """Frames per phase and stream, and dropped frames, from the source's index if it has one."""
    index = getattr(src, "entries", None)
    if index is None:
        return {}
    counts: dict = {}
    dropped = 0
    for rec in index:
        key = f"{rec['phase']}/{rec['stream']}"
        counts[key] = counts.get(key, 0) + 1
        dropped += int(rec.get("dropped_packets", 0) > 0)
    return {"by_phase_stream": counts, "total": len(index), "with_dropped_packets": dropped,
            "dropped_frames": int(getattr(src, "dropped_frames", 0))}


def accuracy_figures(results: dict, gt, meta: dict) -> dict:
    """Figures for each stage that ran, against the recording's ground truth.

    The board frame is defined only up to a quarter turn about z (four identical circles),
    so the estimate is first rotated by the quarter turn that best fits the true poses.
    """
    out: dict = ir_calibration_figures(results.get("calibrate"), gt)
    geo = results.get("geometry")
    poses = _get(gt, "poses")
    S = np.eye(4)
    if geo is not None and poses:
        sel = np.array([int(i) in poses for i in geo.frame_ids], bool)
        if sel.sum() >= 3:
            T_gt = np.stack([poses[int(i)] for i in geo.frame_ids[sel]])
            T_est = geo.T_board_depth[sel]
            if geo.board_found:
                S = accuracy.board_symmetry(T_est, T_gt)
            out["ate_m"] = accuracy.ate_rmse_m(S @ T_est, T_gt, align=not geo.board_found)
            if geo.board_found:
                # The board frame's error: the rigid move that best lays the estimated camera path on the true one.
                A = accuracy.align_rigid((S @ T_est)[:, :3, 3], T_gt[:, :3, 3])
                out["board_frame_err_m"] = float(np.linalg.norm(A[:3, 3]))
                out["board_frame_err_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(A[:3, :3]) - 1) / 2, -1, 1))))
    out.update(environment_figures(results.get("environment"), gt, S))
    obj = _get(gt, "object")
    if obj is None or geo is None:
        return out
    points = np.asarray(geo.points_board, np.float64) @ S[:3, :3].T
    if len(getattr(geo, "mesh_vertices_board", ())):
        mesh_v = np.asarray(geo.mesh_vertices_board, np.float64) @ S[:3, :3].T
        out["surface_mean_m"] = surface_distance_m(mesh_v, obj["vertices"], obj["faces"])
    refl = results.get("reflectance")
    if refl is None:
        return out
    truth = surface_values(points, obj["vertices"], obj["faces"], obj["cluster"], blend=False)
    k_true = int(obj["cluster"].max()) + 1
    alb = results.get("albedo")
    labels = labels_in_use(refl, alb)
    mapping, acc = accuracy.best_label_matching(labels, truth, len(refl.alpha), k_true)
    out["label_accuracy"] = acc
    out.update(_near_highlight_labels(refl, labels, truth, mapping, points))
    alpha_true = np.array([obj["alpha"][obj["cluster"] == c].mean() for c in range(k_true)])
    rel = [float(accuracy.relative_error(refl.alpha[e], alpha_true[t])) for e, t in mapping.items()
           if alpha_true[t] > 0]
    out["alpha"] = [float(a) for a in refl.alpha]
    out["alpha_rel_err"] = rel
    out["alpha_rel_err_max"] = max(rel) if rel else None
    if alb is not None:
        rho_d_true = surface_values(points, obj["vertices"], obj["faces"], obj["rho_d"], blend=True)
        seen = alb.seen_count >= 5
        if seen.any():
            rmse = np.sqrt(((alb.rho_d[seen] - rho_d_true[seen]) ** 2).mean(0))
            out["rho_d_rmse"] = rmse.tolist()
            out["rho_d_rmse_max"] = float(rmse.max())
        rs_true = np.array([obj["rho_s"][obj["cluster"] == c].mean(0) for c in range(k_true)])
        rel_s = [float(np.max(accuracy.relative_error(alb.rho_s[e], rs_true[t]))) for e, t in mapping.items()
                 if np.max(rs_true[t]) > 0]
        out["rho_s_rel_err"] = rel_s
        sigma = np.asarray(getattr(alb, "rho_s_sigma", np.zeros((0, 3))))
        if len(sigma) == len(alb.rho_s):
            # the stage's own uncertainty beside the error, in the same order
            out["rho_s_rel_sigma"] = [float(np.max(sigma[e]) / max(float(np.max(alb.rho_s[e])), 1e-6))
                                      for e, t in mapping.items() if np.max(rs_true[t]) > 0]
        out["rho_s_rel_err_max"] = max(rel_s) if rel_s else None
    return out


def ir_calibration_figures(calib, gt) -> dict:
    """The IR calibration against the virtual Kinect it was made for (the scan's ground
    truth names the same device's sensor): the error of gamma and of the background
    (counts), and the emitter gain map's median relative error per measured cell against
    the simulator's pattern, where the two grids share their cells (same pitch, centred)."""
    sensor = gt.json("sensor.json") if calib is not None and hasattr(gt, "json") else None
    if not sensor or "ir" not in sensor:
        return {}
    ir = sensor["ir"]
    out = {"ir_gamma_err": abs(float(calib.gamma) - float(ir["response_gamma"])),
           "ir_background_err": abs(float(calib.background) - float(ir["background"]))}
    gm = calib.gain_map()
    pattern = (gt.npz("emitter.npz") or {}).get("gain")
    if gm is None or pattern is None or float(ir.get("pattern_f_px", 0)) != gm.f_px:
        return out
    dv, du = (np.array(pattern.shape) - gm.gain.shape) // 2
    if dv < 0 or du < 0:
        return out
    truth = pattern[dv:dv + gm.gain.shape[0], du:du + gm.gain.shape[1]].astype(np.float64)
    from .calib.emitter_gain import MIN_SAMPLES

    m = gm.n_samples >= MIN_SAMPLES
    if m.any():
        out["emitter_gain_rel_err"] = float(np.median(np.abs(gm.gain[m] / (truth[m] / truth[m].mean()) - 1)))
    return out


def _near_highlight_labels(refl, labels: np.ndarray, truth: np.ndarray, mapping: dict,
                           points: np.ndarray | None = None) -> dict:
    """Label accuracy over the points whose leaf buffer saw their highlight
    (:func:`.brdf.stage.highlight_seen_leaves`), with the labels matched as for all
    points, and those points' share: what the IR samples can tell apart, beside what
    neighbours had to fill in (docs/reflectometry.md). With the points (N, 3), also
    ``label_accuracy_spread``: those leaves labelled right and the rest from the nearest of
    them (:func:`accuracy.spread_label_oracle`)."""
    from .brdf.stage import highlight_seen_leaves

    near_leaf = highlight_seen_leaves(getattr(refl, "leaf_sums", None), getattr(refl, "w_min", 0.0))
    if near_leaf is None or len(refl.leaf_of_point) != len(truth):
        return {}
    near = near_leaf[refl.leaf_of_point]
    out = {"near_highlight_share": float(near.mean())}
    if near.any():
        mapped = np.array([mapping.get(int(e), -1) for e in range(len(refl.alpha))])[labels[near]]
        out["label_accuracy_near_highlight"] = float((mapped == truth[near]).mean())
        if points is not None:
            out["label_accuracy_spread"] = accuracy.spread_label_oracle(points, truth, refl.leaf_of_point, near_leaf)
    return out


def environment_figures(env, gt, S: np.ndarray) -> dict:
    """The ball's centre and radius and the environment map's luminance against the truth.

    The map is compared where it was seen, after the one global scale that white
    calibration leaves free; S (4, 4) is the board's quarter turn found from the poses.
    """
    out: dict = {}
    ball, env_true = _get(gt, "ball"), _get(gt, "environment")
    if env is None or not np.isfinite(env.ball_center_board).all():
        return out
    if ball is not None:
        c_true = np.asarray(ball["center_board_m"], np.float64)
        out["ball_center_err_m"] = float(np.linalg.norm(S[:3, :3] @ env.ball_center_board - c_true))
        out["ball_radius_rel_err"] = float(abs(env.ball_radius_m - ball["radius_m"]) / ball["radius_m"])
    if env_true is not None:
        from .sphere_map import equirect_to_squares

        # The truth as the map's own resolution represents it, turned by the board's quarter
        # turn (a roll of the equirectangular image): lamps are a few texels wide, so
        # comparing texel means with point samples of the truth would be mostly aliasing.
        k = int(round(np.degrees(np.arctan2(S[1, 0], S[0, 0])) / 90.0))
        truth = np.roll(np.asarray(env_true, np.float32), -k * env_true.shape[1] // 4, axis=1)
        seen = env.env_weight > 0
        lum = np.array([0.2126, 0.7152, 0.0722])
        Lt = equirect_to_squares(truth, env.env_squares.shape[1])[seen].astype(np.float64) @ lum
        L = np.asarray(env.env_squares, np.float64)[seen] @ lum
        if len(L) and (L * L).sum() > 0 and Lt.mean() > 0:
            scale = (L * Lt).sum() / (L * L).sum()
            out["environment_rel_rmse"] = float(np.sqrt(((scale * L - Lt) ** 2).mean()) / Lt.mean())
    return out


def _get(gt, name: str):
    v = getattr(gt, name, None)
    return v() if callable(v) else v


def surface_distance_m(vertices: np.ndarray, true_vertices: np.ndarray, true_faces: np.ndarray) -> float:
    """Mean distance from the fused mesh's vertices to the true surface, metres."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(true_vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(true_faces, np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(vertices, np.float32))).numpy()
    return float(d.mean())


def surface_values(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray,
                   blend: bool) -> np.ndarray:
    """Ground-truth per-vertex values (V, ...) at the true surface's point nearest each
    estimated point (N, 3) -> (N, ...), read the way the virtual Kinect renders them:
    blended over the triangle by barycentric weights (``blend``, albedo), else the
    triangle's nearest corner (cluster labels never blend). A nearest-vertex look-up
    would put a step where the renderer draws a ramp one triangle wide.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    near = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    corners = np.asarray(faces, np.int64)[near["primitive_ids"].numpy().astype(np.int64)]
    uv = near["primitive_uvs"].numpy().astype(np.float64)
    w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)      # (N, 3)
    values = np.asarray(values)
    if not blend:
        return values[corners[np.arange(len(corners)), np.argmax(w, 1)]]
    return np.einsum("nk,nk...->n...", w, values[corners].astype(np.float64))


def accuracy_table(report: dict) -> str:
    """A short text table of the accuracy figures and their targets."""
    acc = report.get("accuracy") or {}
    lines = ["figure                     value        target"]
    for key, val in acc.items():
        if isinstance(val, list):
            shown = ", ".join(f"{v:.4g}" for v in val)
        elif val is None:
            shown = "n/a"
        else:
            shown = f"{val:.4g}"
        op, tgt = TARGETS.get(key, ("", None))
        lines.append(f"{key:26s} {shown:12s} {op + ' ' + str(tgt) if tgt is not None else ''}")
    if report.get("missing_stages"):
        lines.append("still missing: " + "; ".join(f"{k} ({v})" for k, v in report["missing_stages"].items()))
    return "\n".join(lines)
