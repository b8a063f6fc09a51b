"""Tracking a sweep of depth frames into one model, in the board frame (shared by the
geometry and environment stages).

The board frame comes from the circles in an IR or RGB frame taken with a depth frame:
directly when the first frame shows them, else through the model when a later phase
starts (``relocalise.py``), since each phase is its own sweep and the geometry phase
may hold depth alone. Once the board is known, the circles seen in each same-instant
IR or RGB image are matched to the board as the predicted pose places them and join
the alignment as ray anchors (``icp.py``): they hold the turn about a ball's axis that
depth cannot see, and stop drift. When the circles are not where the motion puts them
and too few are seen to give the board alone (a fast sweep; one or two circles beside
the emitter's highlight on the ball), that turn is searched for (``turn_to_circles``):
left to depth, the pose falls behind until a later board fix names the circles a
quarter turn off. Lost frames are retried from the markers when they are in view, else
from where the motion before the loss carries the sensor (``coasted_pose``), which also
names the circles after a short loss.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import groupby
from typing import Generator

import numpy as np

from ..calib.depth import intrinsics
from ..kinect.decode import demosaic_grbg
from ..session import Progress
from .depth_scale import depth_metres_checked
from .fusion import FusionParams, KinectFusion, RayAnchors, rigid_power, rotation_deg
from .markers import MarkerError, board_pose, detect_circles, match_circles, mean_rigid
from .points import vertex_normals
from .relocalise import relocalise_board


@dataclass
class TrackLog:
    kf: KinectFusion
    ids: list = field(default_factory=list)
    times: list = field(default_factory=list)
    poses: list = field(default_factory=list)      # T_world_depth of tracked frames
    lost: list = field(default_factory=list)
    T_board_W: np.ndarray | None = None            # the model's world frame in board coordinates
    warnings: list = field(default_factory=list)

    def T_board_depth(self) -> np.ndarray:
        T = self.T_board_W if self.T_board_W is not None else np.eye(4)
        return np.array([T @ p for p in self.poses]) if self.poses else np.zeros((0, 4, 4))


def _marker_image(frames: list, meta: dict):
    """(image, K, T_depth_img) of an IR or RGB frame in a same-instant group, or None."""
    for fr in frames:
        if fr.stream == "ir":
            return fr.data, intrinsics(meta["ir"]), np.eye(4)
    for fr in frames:
        if fr.stream == "rgb":
            img = demosaic_grbg(fr.data) if fr.data.ndim == 2 else fr.data
            return img, intrinsics(meta["rgb"]), np.asarray(meta["rgb"]["T_depth_rgb"], np.float64)
    return None


@dataclass
class MarkerView:
    """The circles found in one same-instant IR or RGB image.

    centers_px: (k, 2); areas_px: (k,); K_img (3, 3) that image's intrinsics;
    T_depth_img (4, 4) maps its camera's coordinates to the depth camera's.
    """

    centers_px: np.ndarray
    areas_px: np.ndarray
    K_img: np.ndarray
    T_depth_img: np.ndarray

    @classmethod
    def of(cls, frames: list, meta: dict) -> "MarkerView | None":
        mi = _marker_image(frames, meta)
        if mi is None or "markers" not in meta:
            return None
        img, K_img, T_depth_img = mi
        circles = detect_circles(img)
        return cls(np.array([c.center_px for c in circles]).reshape(-1, 2),
                   np.array([c.area_px for c in circles], np.float64), K_img, T_depth_img)

    def board(self, depth_m: np.ndarray, meta: dict, hint: np.ndarray | None, where: str,
              predicted: bool = True, max_turn_deg: float | None = None):
        """T_board_depth (4, 4) from three or more circles and the depth map, or None.

        A hint (the expected T_board_depth) picks the labelling nearest to it; with
        ``predicted``, only the circles it predicts are tried (the fast path while tracking);
        with ``max_turn_deg``, a board turned further than that from the hint is None."""
        centers = self.centers_px
        hint_img = None if hint is None else hint @ self.T_depth_img
        if hint_img is not None and predicted:
            centers = match_circles(centers, self.K_img, hint_img, meta["markers"], self.areas_px)[1]
        if len(centers) < 3:
            return None
        try:
            bp = board_pose(centers, self.K_img, depth_m, intrinsics(meta["depth"]), meta["markers"],
                            T_depth_img=self.T_depth_img, T_board_cam_hint=hint_img, frame=where)
        except MarkerError:
            return None
        T = bp.T_board_cam @ np.linalg.inv(self.T_depth_img)
        if max_turn_deg is not None and hint is not None and rotation_deg(hint[:3, :3].T @ T[:3, :3]) > max_turn_deg:
            return None
        return T

    def anchors(self, markers_meta: dict, T_board_W: np.ndarray, T_world_depth: np.ndarray,
                depth_m: np.ndarray | None = None, K_depth: np.ndarray | None = None,
                tol_m: float = 0.02) -> RayAnchors | None:
        """The circles matched to the board as the pose T_world_depth predicts them, as rays.

        With the frame's depth (depth_m (H, W) metres, K_depth (3, 3)), a detection that
        something stands in front of is dropped: around where its ray meets the predicted
        board plane, the depth map must not read more than ``tol_m`` nearer. A lamp mirrored on the
        ball is a bright round blob too, and matched to a circle hidden behind the ball it
        would pull the pose around the ball's axis, which depth alone cannot hold.
        """
        T_board_depth = T_board_W @ T_world_depth
        labels, px = match_circles(self.centers_px, self.K_img, T_board_depth @ self.T_depth_img,
                                   markers_meta, self.areas_px)
        d_img = np.stack([(px[:, 0] - self.K_img[0, 2]) / self.K_img[0, 0],
                          (px[:, 1] - self.K_img[1, 2]) / self.K_img[1, 1], np.ones(len(px))], 1)
        d = d_img @ self.T_depth_img[:3, :3].T
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        if depth_m is not None and len(labels):
            keep = _nothing_in_front(self.T_depth_img[:3, 3], d, T_board_depth, depth_m, K_depth,
                                     float(markers_meta["radius_m"]), tol_m)
            labels, d = labels[keep], d[keep]
        if len(labels) == 0:
            return None
        layout = np.asarray(markers_meta["centers_m"], np.float64)[labels]
        X_board = np.concatenate([layout, np.zeros((len(labels), 1))], 1)
        T_W_board = np.linalg.inv(T_board_W)
        return RayAnchors(np.repeat(self.T_depth_img[None, :3, 3], len(labels), 0), d,
                          X_board @ T_W_board[:3, :3].T + T_W_board[:3, 3], labels)


def _nothing_in_front(origin_d: np.ndarray, dirs_d: np.ndarray, T_board_depth: np.ndarray, depth_m: np.ndarray,
                      K_depth: np.ndarray, radius_m: float, tol_m: float) -> np.ndarray:
    """(A,) bool: rays (origin (3,), unit dirs (A, 3), depth-camera coordinates) whose circle of
    ``radius_m`` on the board plane z = 0 (T_board_depth (4, 4)) the depth map does not see
    anywhere more than tol_m nearer than the plane. The whole disc's window is read because a blob near the
    ball's silhouette has its centre's ray just clear of the ball. Rays that miss the plane or
    land outside the depth map are kept: they cannot be judged."""
    R, t = T_board_depth[:3, :3], T_board_depth[:3, 3]
    o_b, d_b = R @ origin_d + t, dirs_d @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o_b[2] / d_b[:, 2]
    X = origin_d + np.where(s > 0, s, 0.0)[:, None] * dirs_d          # on the plane, depth camera
    h, w = depth_m.shape
    keep = np.ones(len(X), bool)
    for k, (x, y, z) in enumerate(X):
        if not (s[k] > 0 and z > 1e-6):
            continue
        u, v = K_depth[0, 0] * x / z + K_depth[0, 2], K_depth[1, 1] * y / z + K_depth[1, 2]
        r = max(2, int(np.ceil(radius_m * K_depth[0, 0] / z)))
        u0, u1, v0, v1 = max(int(u) - r, 0), min(int(u) + r + 1, w), max(int(v) - r, 0), min(int(v) + r + 1, h)
        vv, uu = np.mgrid[v0:v1, u0:u1]
        # The plane's own depth at each pixel of the window: the board is seen tilted.
        along = (R[2, 0] * (uu - K_depth[0, 2]) / K_depth[0, 0] + R[2, 1] * (vv - K_depth[1, 2]) / K_depth[1, 1]
                 + R[2, 2])
        with np.errstate(divide="ignore"):
            z_plane = np.where(np.abs(along) > 1e-9, -t[2] / along, np.inf)
        win = depth_m[v0:v1, u0:u1]
        keep[k] = not np.any((win > 0) & (win < z_plane - tol_m))
    return keep


def _points_cam(depth_m: np.ndarray, K: np.ndarray, step: int = 4) -> np.ndarray:
    d = depth_m[::step, ::step]
    v, u = np.nonzero(d > 0)
    z = d[v, u]
    return np.stack([(u * step - K[0, 2]) / K[0, 0] * z, (v * step - K[1, 2]) / K[1, 1] * z, z], 1)


# A board from the circles of a frame that follows a tracked one is refused beyond this turn
# from the prediction: the square board's labelling nearest to the prediction is then no
# longer the sweep's, and such a board is made of blobs that are not circles (a glossy
# object's highlights: spot seed 1 took one 216 degrees off).
MAX_FIX_TURN_DEG = 45.0

# How much of the tracked path before a loss sets the motion it is carried on with: long
# enough to average out the hand's wobble from frame to frame (1-2 degrees a frame).
COAST_WINDOW_S = 0.5
# How long a loss may last for the circles' labelling to follow the motion carried on
# (at 30 degrees/s, 60 degrees of orbit; a quarter turn off needs the carried motion 45
# degrees wrong). A longer loss has the turns tried against the model.
COAST_MAX_S = 2.0

# Turns about the board's vertical axis that turn_to_circles tries: a hand-held sweep that
# a subsampled recording shows every ninth sensor frame moves about 10 degrees between frames.
TURN_SEARCH_DEG = np.arange(-30.0, 30.5, 2.0)


def _turn_z(a_rad: float) -> np.ndarray:
    """(4, 4) rotation by a_rad about z."""
    Rz = np.eye(4)
    Rz[:2, :2] = [[np.cos(a_rad), -np.sin(a_rad)], [np.sin(a_rad), np.cos(a_rad)]]
    return Rz


def turned_about_board(T_board_W: np.ndarray, T_world_cam: np.ndarray, deg: float) -> np.ndarray:
    """T_world_cam (4, 4) carried ``deg`` degrees about the board's z axis through its origin."""
    return np.linalg.inv(T_board_W) @ _turn_z(np.radians(deg)) @ T_board_W @ T_world_cam


def turn_to_circles(view: MarkerView, markers_meta: dict, T_board_W: np.ndarray, T_world_depth: np.ndarray,
                    depth_m: np.ndarray, K_depth: np.ndarray) -> tuple[np.ndarray, RayAnchors] | None:
    """The pose T_world_depth (4, 4) turned about the board's vertical axis to where the most
    circles match (ties: the smallest mean angle between their rays and the circles), with
    those circles as anchors; None when no turn in TURN_SEARCH_DEG matches any.

    That turn is the motion depth cannot see when the object is round about the board's
    centre (a ball), so a sweep that outruns the motion model stays behind on it. Blobs
    with something in front of the board (the emitter's highlight on the ball) never match
    (``MarkerView.anchors``); a turn under 45 degrees cannot take one circle for another.
    """
    best, best_key = None, None
    for deg in TURN_SEARCH_DEG:
        T = turned_about_board(T_board_W, T_world_depth, float(deg))
        a = view.anchors(markers_meta, T_board_W, T, depth_m, K_depth)
        if a is None:
            continue
        T_cam_W = np.linalg.inv(T)
        to_circle = a.point_world @ T_cam_W[:3, :3].T + T_cam_W[:3, 3] - a.origin_cam
        cos = (to_circle * a.dir_cam).sum(1) / np.maximum(np.linalg.norm(to_circle, axis=1), 1e-12)
        key = (-len(a), float(np.mean(np.arccos(np.clip(cos, -1.0, 1.0)))))
        if best_key is None or key < best_key:
            best, best_key = (T, a), key
    return best


def _quarter_turn_symmetric(centers_m) -> bool:
    C = np.asarray(centers_m, np.float64)
    R = C @ np.array([[0.0, 1.0], [-1.0, 0.0]])   # rotated by 90 degrees
    return bool(np.all(np.min(np.linalg.norm(R[:, None] - C[None], axis=2), axis=1) < 1e-6))


def coasted_pose(times: list, poses: list, t_s: float, window_s: float = COAST_WINDOW_S) -> np.ndarray:
    """T_world_cam (4, 4) at t_s for a sensor that kept the motion of the last ``window_s``
    of its tracked path (times (M,) s, poses (M, 4, 4)); the last pose when fewer than two
    are tracked.

    While tracking is lost the hand moves on: after 1.5 s of a 30 degree/s sweep the last
    pose is 45 degrees behind, and the circles' labelling nearest to it is a quarter turn
    off, which nothing else can tell on an object that looks the same from every side.
    """
    k = len(poses) - 1
    j = int(np.searchsorted(np.asarray(times), times[k] - window_s, side="right")) - 1
    j = min(max(j, 0), k)
    if j == k or times[k] <= times[j]:
        return np.asarray(poses[k], np.float64)
    V = np.linalg.inv(poses[j]) @ poses[k]
    return poses[k] @ rigid_power(V, (t_s - times[k]) / (times[k] - times[j]))


def _best_labelling(kf: KinectFusion, depth_m: np.ndarray, T_W_board: np.ndarray, T_board_depth: np.ndarray,
                    markers_meta: dict) -> np.ndarray:
    """The start pose for a frame whose circles were labelled without a nearby pose.

    A square layout leaves the labelling a quarter turn open; each of the four board
    frames is tried against the model and the best-fitting one is kept. The fit favours
    views of what the model has already seen, so on an object that looks the same a
    quarter turn on (a ball at the board's centre) it can name the wrong turn: after a
    short loss the labelling follows the motion instead (``COAST_MAX_S``).
    """
    turns = range(4) if _quarter_turn_symmetric(markers_meta["centers_m"]) else range(1)
    best, best_fit = T_W_board @ T_board_depth, -1.0
    for k in turns:
        guess = T_W_board @ _turn_z(k * np.pi / 2) @ T_board_depth
        res = kf.peek(depth_m, guess)
        if res.ok and res.fitness > best_fit:
            best, best_fit = guess, res.fitness
    return best


def track_sequence(source, stage: str, phases: tuple[str, ...], integrate_phases: tuple[str, ...],
                   params: FusionParams) -> Generator[Progress, None, TrackLog]:
    """Track every depth frame of ``phases`` (integrating those of ``integrate_phases``),
    yielding a Progress per frame; returns the TrackLog."""
    meta = source.meta
    K = intrinsics(meta["depth"])
    shape = (int(meta["depth"]["height"]), int(meta["depth"]["width"]))
    kf = KinectFusion(K, shape, params)
    log = TrackLog(kf)
    n_total = max(1, len(source)) if hasattr(source, "__len__") else None
    ids, times, poses, lost = log.ids, log.times, log.poses, log.lost
    T_board_W = None            # the board in the model's world frame, once known
    board_Ts: list = []         # its estimates from single frames, averaged into T_board_W
    prev_phase, lost_since = None, None
    cam_sum, cam_n = np.zeros(3), 0

    groups = groupby((f for f in source.frames(streams=("depth", "ir", "rgb")) if f.phase in phases),
                     key=lambda f: (f.phase, f.t))
    for (phase, t), grp in groups:
        grp = list(grp)
        dfr = next((f for f in grp if f.stream == "depth"), None)
        if dfr is None:
            continue
        where = f"frame {dfr.i} ({phase})"
        depth_m = depth_metres_checked(dfr.data, meta["depth"], where)
        new_phase = phase != prev_phase and prev_phase is not None
        need_board = T_board_W is None or lost_since is not None
        T_expected = kf.T_world_cam if lost_since is None or not poses else coasted_pose(times, poses, t)
        hint = None if T_board_W is None else T_board_W @ T_expected
        view = MarkerView.of(grp, meta)
        T_bd, T_seen = None, None     # the board from this frame's circles: as needed, or after a fast turn
        if need_board and view is not None:
            T_bd = view.board(depth_m, meta, hint, where, predicted=lost_since is None)

        if kf.n_integrated == 0 and not ids:
            # The first frame founds the model; the board frame is the world when it is seen.
            if T_bd is not None:
                kf.T_world_cam = T_bd.copy()
                T_board_W = np.eye(4)
                board_Ts = [T_board_W]
            res = kf.track(depth_m)
        elif lost_since is not None or (new_phase and T_board_W is None):
            guess = None
            if T_bd is not None and T_board_W is None:
                cam_up = cam_sum / max(cam_n, 1)
                V, F = kf.extract_mesh()
                rel = relocalise_board(_points_cam(depth_m, K) @ T_bd[:3, :3].T + T_bd[:3, 3],
                                       V, vertex_normals(V, F), cam_up - V.mean(0))
                if rel.fitness > 0.3:
                    T_board_W = np.linalg.inv(rel.T_model_board)
                    board_Ts = [T_board_W]
                    yield Progress(stage, 0.0, f"{where}: board located in the model "
                                   f"(fit {rel.fitness:.0%}, {rel.rmse_m * 1000:.1f} mm)")
            if T_bd is not None and T_board_W is not None:
                coasted = hint is not None and lost_since is not None and times and t - times[-1] <= COAST_MAX_S
                guess = np.linalg.inv(T_board_W) @ T_bd if coasted else \
                    _best_labelling(kf, depth_m, np.linalg.inv(T_board_W), T_bd, meta["markers"])
            res = kf.track(depth_m, T_expected if guess is None and lost_since is not None else guess)
        else:
            # The sensor does not move when the streams switch, so a new phase tracks on.
            anchors, guess = None, None
            if view is not None and T_board_W is not None:
                T_pred = kf.predicted_pose()
                anchors = view.anchors(meta["markers"], T_board_W, T_pred, depth_m, K)
                if (anchors is None or len(anchors) < 2) and len(view.centers_px) >= 3:
                    # The circles are not where the motion so far puts them (a fast turn that
                    # depth alone would miss on a ball): start from the board they show.
                    T_seen = view.board(depth_m, meta, T_board_W @ T_pred, where, predicted=False,
                                        max_turn_deg=MAX_FIX_TURN_DEG)
                    if T_seen is not None:
                        guess = np.linalg.inv(T_board_W) @ T_seen
                        anchors = view.anchors(meta["markers"], T_board_W, guess, depth_m, K)
                if guess is None and (anchors is None or len(anchors) < 2) and len(view.centers_px):
                    # Too few circles for a board of their own (one or two beside a highlight
                    # on the ball): find the turn that brings them to where they are seen.
                    turned = turn_to_circles(view, meta["markers"], T_board_W, T_pred, depth_m, K)
                    if turned is not None and len(turned[1]) > (0 if anchors is None else len(anchors)):
                        guess, anchors = turned
            res = kf.track(depth_m, guess, anchors=anchors)
            if res.ok and T_board_W is not None and 0 < len(board_Ts) < params.board_frames and view is not None:
                T_bd = view.board(depth_m, meta, T_board_W @ res.T_world_cam, where)
            if res.ok and T_bd is not None:
                board_Ts.append(T_bd @ np.linalg.inv(res.T_world_cam))
                T_board_W = mean_rigid(np.stack(board_Ts))
        if not res.ok and T_board_W is not None and view is not None:
            # Depth cannot be aligned (the view is mostly new, or the motion too fast), but
            # the circles give the pose on their own: take it, and fuse from it.
            if T_bd is None:
                T_bd = T_seen if T_seen is not None else \
                    view.board(depth_m, meta, T_board_W @ T_expected, where, predicted=False)
            if T_bd is not None:
                res = kf.place(np.linalg.inv(T_board_W) @ T_bd, f"pose from the circles alone ({res.reason})")

        if res.ok:
            if lost_since is not None:
                log.warnings.append(f"tracking lost from frame {lost_since} to frame {dfr.i}, then recovered")
                lost_since = None
            if phase in integrate_phases:
                kf.integrate(depth_m, res.T_world_cam)
            ids.append(dfr.i)
            times.append(dfr.t)
            poses.append(res.T_world_cam)
            cam_sum += res.T_world_cam[:3, 3]
            cam_n += 1
        else:
            lost.append(dfr.i)
            if lost_since is None:
                lost_since = dfr.i
                yield Progress(stage, 0.0, f"{where}: tracking lost ({res.reason}); "
                               "move back to where tracking was good", warnings=[res.reason])
        prev_phase = phase
        T_now = (T_board_W if T_board_W is not None else np.eye(4)) @ kf.T_world_cam
        frac = min(0.99, dfr.i / n_total) if n_total else 0.5
        yield Progress(stage, frac, f"{where}: {'tracked' if res.ok else 'lost'}",
                       preview={"n_tracked": len(ids), "n_lost": len(lost), "n_integrated": kf.n_integrated,
                                "T_board_depth": T_now})
    if lost_since is not None:
        log.warnings.append(f"tracking lost from frame {lost_since} to the end")

    log.T_board_W = T_board_W
    return log
