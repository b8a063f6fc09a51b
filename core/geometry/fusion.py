"""KinectFusion on open3d's tensor pipeline (§4.1): track, integrate, extract.

The model is a TSDF in an open3d ``VoxelBlockGrid``. Each new depth frame is tracked
frame-to-model: the model is ray-cast from the last pose, and the frame is aligned to
that prediction by projective point-to-plane ICP over a depth pyramid (``icp.py``). A frame whose alignment is singular, fits
too few pixels, leaves a large residual or jumps implausibly far counts as lost: it is
not integrated, and the next frames are tried again from the last good pose (or from a
pose the caller supplies, e.g. from the markers) until tracking locks on again. Circles
seen in the same instant can be passed as ray anchors (``icp.py``), which hold the
motions depth cannot see.

Poses are ``T_world_cam`` (camera coordinates -> world); open3d wants the inverse, its
"extrinsic". The world is whatever frame the first pose is given in (the board frame
when the markers are seen).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from ..calib.depth import camera_rays
from .icp import icp_point_to_plane


@dataclass
class FusionParams:
    """Volume and tracking settings. Defaults suit a tabletop object at 0.4-1 m."""

    voxel_m: float = 0.003
    trunc_voxels: float = 4.0          # truncation distance in voxels
    block_resolution: int = 8
    block_count: int = 60_000
    depth_min_m: float = 0.2
    depth_max_m: float = 1.2
    # Gauss-Newton steps per pyramid level, finest level first.
    iterations: tuple[int, ...] = (4, 4, 6)
    track_scale: int = 2               # track (and ray-cast) on depth subsampled by this
    outlier_m: float = 0.04            # correspondences farther apart are ignored
    huber_m: float = 0.01
    max_weak_dims: int = 1             # lost when more motions than this are unconstrained
    min_fitness: float = 0.25          # lost below this inlier fraction of valid pixels
    max_rmse_m: float = 0.02           # lost above this inlier residual
    max_step_m: float = 0.10           # lost if one frame moves farther than this ...
    max_step_deg: float = 20.0         # ... or turns more than this
    weight_threshold: float = 3.0      # observations a voxel needs to be ray-cast / extracted
    anchor_share: float = 0.1          # the circle anchors' weight, as a share of the depth term's
    max_anchor_m: float = 0.01         # an anchor farther than this from its ray after alignment is dropped
    board_frames: int = 20             # board poses averaged into the board frame (one frame's is ~1-3 mm off)
    # Integrate at the nearest pixel and cast onto the trilinear zero level (newton_depth):
    # the exact TSDF. Off here (the plain KinectFusion, and the environment stage's); the
    # object scan turns it on (OBJECT_FUSION).
    centred_tsdf: bool = False
    # A depth pixel beside a hole or a jump larger than this is not integrated (0: all are).
    edge_jump_m: float = 0.0


# With the circles anchoring each frame, tracking at a quarter of the resolution with fewer
# steps leaves the ATE within 0.1 mm (three-materials 1.96 -> 1.99 mm, spot 2.36 -> 2.43 mm)
# in half the time; depth alone (no board) drifts more at that resolution, so it keeps the defaults.
ANCHORED_TRACKING = {"track_scale": 4, "iterations": (2, 3, 4)}

# The object scan's fusion (the geometry stage): the exact TSDF, and no integration beside
# depth holes and jumps, where the grazing pixels pull a projective TSDF in. On the fresh
# full virtual sessions (three presets x three seeds) the ATE goes from about 2 mm to 0.7-1 mm
# and the points from 0.6 mm inside the true surface to 0.3 mm, and the stages after geometry
# gain more targets than they lose (docs/geometry.md, "The exact TSDF by default").
# A truncation band of 2.5 voxels (7.5 mm), not 4 (12 mm): where a part is thinner than the
# band (Spot's tail, ears and horns) one side's band overwrites the other's, and the normals
# there were 20-60 degrees off; rho_d = L / D(n) carries that. On the same nine sessions
# rho_d's worst channel drops on every one (Spot 0.067-0.069 -> 0.050-0.055), and the labels
# move by -0.07 to +0.02 (docs/geometry.md, "A narrower truncation band").
OBJECT_FUSION = {"centred_tsdf": True, "edge_jump_m": 0.02, "trunc_voxels": 2.5}


def fusion_params(options: dict, board_in_view: bool, stage: str = "geometry") -> FusionParams:
    """FusionParams from a stage's options: any of its fields by name (a room-scale recording
    wants 1 cm voxels and a 4 m range, say), over the anchored-tracking settings when the
    recording has the board. stage names the options in errors."""
    base = dict(ANCHORED_TRACKING) if board_in_view else {}
    for f in fields(FusionParams):
        if f.name in options:
            default = getattr(FusionParams, f.name)
            try:
                base[f.name] = tuple(int(v) for v in options[f.name]) if isinstance(default, tuple) \
                    else type(default)(options[f.name])
            except (TypeError, ValueError) as e:
                raise ValueError(f"option {stage}.{f.name}={options[f.name]!r}: must be like {default!r}") from e
    return FusionParams(**base)


@dataclass
class TrackResult:
    ok: bool
    T_world_cam: np.ndarray            # (4, 4): the new pose, or the last good one when lost
    fitness: float
    rmse_m: float
    reason: str = ""
    anchor_m: np.ndarray | None = None  # (A,) each anchor's distance to its ray after alignment


@dataclass
class RayAnchors:
    """Points known in the world seen as rays from the camera (the circle centres).

    origin_cam, dir_cam: (A, 3) ray origins and unit directions in the depth camera's
    coordinates; point_world: (A, 3) the points in world coordinates; label: (A,) which
    layout circle each is.
    """

    origin_cam: np.ndarray
    dir_cam: np.ndarray
    point_world: np.ndarray
    label: np.ndarray

    def __len__(self) -> int:
        return len(self.label)

    def subset(self, keep: np.ndarray) -> "RayAnchors":
        return RayAnchors(self.origin_cam[keep], self.dir_cam[keep], self.point_world[keep], self.label[keep])


# The corners of a TSDF cell in the order of open3d's ray-cast "index" and "interp_ratio"
# outputs: corner k is offset (k & 1, k >> 1 & 1, k >> 2 & 1) voxels along (x, y, z).
CELL_CORNERS = np.array([[k & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], np.float64)


def newton_depth(depth_m: np.ndarray, corner_tsdf: np.ndarray, corner_w: np.ndarray, rays_cam: np.ndarray,
                 R_world_cam: np.ndarray, voxel_m: float, trunc_m: float) -> np.ndarray:
    """Ray-cast depths moved onto the zero level of the trilinear TSDF by one Newton step.

    depth_m (H, W): the ray cast's depths along the optical axis (0 = no hit); corner_tsdf,
    corner_w (H, W, 8): the normalised TSDF (distance / trunc_m) at the hit's cell corners
    (:data:`CELL_CORNERS`) and their trilinear weights, 0 where a corner is unobserved;
    rays_cam (H, W, 3): unit ray directions in the camera; R_world_cam (3, 3): the camera's
    rotation into the voxel grid's frame. Returns (H, W) float32.

    The step follows the field's slope along the ray, from the corners. The TSDF is a
    projective distance, which changes faster than depth on a surface seen obliquely, so a
    step of the value alone (a slope of one along z) overshoots: on the Fig. 7 ball,
    integrated at the nearest pixel, the model read 0.71 mm deeper than the frames' own
    depth at the true poses, and 0.24 mm with this step. Where a corner is unobserved, the plain step stands; no step is longer than
    the plain one, nor than 1.5 voxels.
    """
    full = np.all(corner_w > 0, -1)
    wn = corner_w / np.maximum(corner_w.sum(-1), 1e-12)[..., None]
    f = (corner_tsdf * wn).sum(-1)
    r = wn @ CELL_CORNERS                                    # (H, W, 3): the hit's place in its cell
    phi = np.where(CELL_CORNERS > 0, r[..., None, :], 1.0 - r[..., None, :])   # (H, W, 8, 3)
    sign = np.where(CELL_CORNERS > 0, 1.0, -1.0)
    grad = np.stack([((sign[:, ax] * np.prod(np.delete(phi, ax, -1), -1)) * corner_tsdf).sum(-1)
                     for ax in range(3)], -1) / voxel_m          # per metre, in the grid's frame
    along = (grad * (rays_cam @ np.asarray(R_world_cam, np.float64).T)).sum(-1)   # per metre along the ray
    # The slope per metre of depth, in units of the plain step's (-1 / trunc_m), at least 1:
    # a noisy slope read flatter than that makes a step too long, and the ray cast's crossing
    # is biased to one side, so the errors would add up (an unanchored noisy orbit drifted
    # 9 mm in 12 frames instead of 5).
    k = np.where(full, np.maximum(-along * trunc_m / rays_cam[..., 2], 1.0), 1.0)
    dz = np.clip(f * trunc_m / k, -1.5 * voxel_m, 1.5 * voxel_m)
    return np.where(depth_m > 0, depth_m + dz, 0).astype(np.float32)


_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


def drop_depth_edges(depth_m: np.ndarray, jump_m: float, rings: int = 1) -> np.ndarray:
    """depth_m (H, W) with every pixel that has a 4-neighbour missing (0) or farther than
    ``jump_m`` in depth set to 0 (missing), ``rings`` times over (each pass widens the holes
    by a pixel); float32.

    The sensor drops out at grazing angles, so the pixels beside its holes are the grazing
    ones, where a projective TSDF is least reliable: their noise along the ray is several times
    the truncation's share, and a distance past -trunc is not fused while one past +trunc is
    clipped and kept, which pulls the surface inwards."""
    d = np.asarray(depth_m, np.float32)
    edge = d <= 0
    for a, b, ea, eb in ((d[:, :-1], d[:, 1:], edge[:, :-1], edge[:, 1:]), (d[:-1], d[1:], edge[:-1], edge[1:])):
        bad = (a <= 0) | (b <= 0) | (np.abs(a - b) > jump_m)
        ea |= bad
        eb |= bad
    if rings > 1:
        # Every jump is dropped on both sides by the first pass, so the later ones only widen
        # the holes: a 4-neighbour dilation (five rings at 640 x 480: 1.6 ms, against 8.5 ms
        # for five passes).
        edge = cv2.dilate(edge.view(np.uint8), _CROSS, iterations=int(rings) - 1).view(bool)
    return np.where(edge, np.float32(0), d)


def rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation (3, 3), degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _screw_v(w: np.ndarray) -> np.ndarray:
    """The matrix (3, 3) that takes a twist's translation part to the motion's, for the
    rotation vector w (3,)."""
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-6:
        a, b = 0.5 - th * th / 24.0, 1.0 / 6.0 - th * th / 120.0
    else:
        a, b = (1.0 - np.cos(th)) / th ** 2, (th - np.sin(th)) / th ** 3
    return np.eye(3) + a * W + b * (W @ W)


def rigid_power(T: np.ndarray, s: float) -> np.ndarray:
    """T^s (4, 4): the screw motion of the rigid motion T (4, 4) carried on s times (s real;
    rigid_power(T, 2) is T @ T, rigid_power(T, 0.5) its square root), for turns under pi."""
    T = np.asarray(T, np.float64)
    w = cv2.Rodrigues(T[:3, :3])[0].ravel()
    u = np.linalg.solve(_screw_v(w), T[:3, 3])
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(s * w)[0]
    out[:3, 3] = _screw_v(s * w) @ (s * u)
    return out


class KinectFusion:
    """One TSDF model and the camera tracked against it.

    K: (3, 3) depth intrinsics; shape: (H, W) of the depth frames.
    """

    def __init__(self, K: np.ndarray, shape: tuple[int, int], params: FusionParams | None = None,
                 T_world_cam0: np.ndarray | None = None):
        import open3d as o3d
        import open3d.core as o3c

        self._o3d, self._o3c = o3d, o3c
        # The CPU ray-cast logs every buffer reallocation as INFO/WARNING, hundreds per scan;
        # tracking reports its own state through Progress.
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        self.p = params or FusionParams()
        self.K = np.asarray(K, np.float64)
        self.shape = (int(shape[0]), int(shape[1]))
        self.dev = o3c.Device("CPU:0")
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)),
            self.p.voxel_m, self.p.block_resolution, self.p.block_count, self.dev)
        self.T_world_cam = np.eye(4) if T_world_cam0 is None else np.asarray(T_world_cam0, np.float64).copy()
        self.n_integrated = 0
        self._velocity = np.eye(4)     # last frame-to-frame motion, T_prev_cur
        self._blocks = None            # block coordinates touched so far (ray-cast domain)
        self._rays_key, self._rays = None, None
        # open3d's integration reads a voxel's depth at the pixel its projection truncates to,
        # not the nearest one: half a pixel up and left, which on an oblique surface is a depth
        # bias (a plane fused from views 48 deg off its normal meshes 0.6-0.7 mm low; on the
        # Fig. 7 session the camera tracked against such a model sat 1.3 mm too close). With
        # centred_tsdf the principal point handed to it moves by half a pixel, which makes
        # the truncation a rounding (the same plane: within 0.01 mm).
        K_int = self.K.copy()
        if self.p.centred_tsdf:
            K_int[:2, 2] += 0.5
        self._Kt = o3c.Tensor(K_int, o3c.float64)

    # ------------------------------------------------------------ helpers

    def _image(self, depth_m: np.ndarray):
        return self._o3d.t.geometry.Image(self._o3c.Tensor(np.ascontiguousarray(depth_m, np.float32)))

    def _extrinsic(self, T_world_cam: np.ndarray):
        return self._o3c.Tensor(np.linalg.inv(T_world_cam), self._o3c.float64)

    def _unit_rays(self, K: np.ndarray, h: int, w: int) -> np.ndarray:
        """Unit ray directions (h, w, 3) in the camera, kept for the last (K, size) asked."""
        key = (K.tobytes(), h, w)
        if self._rays_key != key:
            r = camera_rays(K, w, h)
            self._rays = (r / np.linalg.norm(r, axis=1, keepdims=True)).reshape(h, w, 3)
            self._rays_key = key
        return self._rays

    def _check_depth(self, depth_m: np.ndarray) -> np.ndarray:
        d = np.asarray(depth_m, np.float32)
        if d.shape != self.shape:
            raise ValueError(f"depth frame is {d.shape}, the fusion volume was set up for {self.shape}")
        return d

    def raycast(self, T_world_cam: np.ndarray, K: np.ndarray | None = None,
                shape: tuple[int, int] | None = None) -> np.ndarray:
        """The model's depth seen from a pose, (H, W) float32 metres (0 = nothing)."""
        K = self.K if K is None else np.asarray(K, np.float64)
        h, w = shape or self.shape
        if self._blocks is None:
            return np.zeros((h, w), np.float32)
        wt = min(self.p.weight_threshold, self.n_integrated - 0.5)
        res = self.vbg.ray_cast(self._blocks, self._o3c.Tensor(K, self._o3c.float64),
                                self._extrinsic(T_world_cam), w, h,
                                ["depth", "index", "interp_ratio", "mask"], 1.0,
                                self.p.depth_min_m, self.p.depth_max_m, wt, self.p.trunc_voxels,
                                max(1, min(8, w // 80)))
        # (The last argument, the ray cast's range-map step, keeps that map >= 80 columns: on a
        # 160-wide image steps of 8 and 4 made open3d 0.20's result differ run to run, by whole
        # hits; 2 and 1 did not, nor 8 on a 320-wide one.)
        # open3d places the crossing between nearest-voxel samples, up to a voxel off
        # (biased toward the camera); a step on the trilinear TSDF there moves it to the
        # model's zero level: its value times the truncation (a projective distance, so along
        # z), or with centred_tsdf a Newton step along the ray.
        tsdf = self.vbg.attribute("tsdf").reshape((-1,)).numpy()
        wts = res["interp_ratio"].numpy() * res["mask"].numpy()
        depth, trunc_m = res["depth"].numpy()[..., 0], self.p.trunc_voxels * self.p.voxel_m
        corners = tsdf[res["index"].numpy()]
        if self.p.centred_tsdf:
            return newton_depth(depth, corners, wts, self._unit_rays(K, h, w),
                                np.asarray(T_world_cam, np.float64)[:3, :3], self.p.voxel_m, trunc_m)
        sdf = (corners * wts).sum(-1) / np.maximum(wts.sum(-1), 1e-9)
        return np.where(depth > 0, depth + sdf * trunc_m, 0).astype(np.float32)

    # ------------------------------------------------------------ tracking

    def predicted_pose(self) -> np.ndarray:
        """T_world_cam (4, 4) expected for the next frame: the last pose moved on by the last motion."""
        return self.T_world_cam @ self._velocity

    def track(self, depth_m: np.ndarray, T_guess: np.ndarray | None = None,
              anchors: RayAnchors | None = None) -> TrackResult:
        """Align a depth frame (H, W) float32 metres to the model, starting from ``T_guess``
        or else from the last pose moved on by the last frame's motion (a hand-held sweep
        is smooth), falling back to the last pose itself. Updates the pose only on success.
        ``anchors`` (circle rays of the same instant) join the alignment."""
        d = self._check_depth(depth_m)
        if T_guess is not None:
            res = self._track_from(d, np.asarray(T_guess, np.float64), anchors)
        else:
            res = self._track_from(d, self.predicted_pose(), anchors)
            if not res.ok and not np.allclose(self._velocity, np.eye(4)):
                res = self._track_from(d, self.T_world_cam, anchors)
        if res.ok:
            self._velocity = np.linalg.inv(self.T_world_cam) @ res.T_world_cam if T_guess is None else np.eye(4)
            self.T_world_cam = res.T_world_cam.copy()
        else:
            self._velocity = np.eye(4)
        return res

    def place(self, T_world_cam: np.ndarray, reason: str) -> TrackResult:
        """Set the pose from elsewhere (the markers) when alignment failed; motion restarts."""
        self.T_world_cam = np.asarray(T_world_cam, np.float64).copy()
        self._velocity = np.eye(4)
        return TrackResult(True, self.T_world_cam.copy(), 0.0, 0.0, reason)

    def peek(self, depth_m: np.ndarray, T_guess: np.ndarray) -> TrackResult:
        """Align from ``T_guess`` without changing the tracker's state (to compare starts)."""
        return self._track_from(self._check_depth(depth_m), np.asarray(T_guess, np.float64))

    def _track_from(self, d: np.ndarray, T_prev: np.ndarray, anchors: RayAnchors | None = None) -> TrackResult:
        if self.n_integrated == 0:
            return TrackResult(True, T_prev.copy(), 1.0, 0.0)
        res = self._align(d, T_prev, anchors)
        if anchors is not None and len(anchors) and res.anchor_m is not None:
            # A circle matched to the wrong blob pulls against the rest: align again without it.
            bad = ~(res.anchor_m <= self.p.max_anchor_m)
            if bad.any():
                keep = ~bad
                res = self._align(d, T_prev, anchors.subset(keep) if keep.any() else None)
        return res

    def _align(self, d: np.ndarray, T_prev: np.ndarray, anchors: RayAnchors | None) -> TrackResult:
        s = self.p.track_scale
        Ks = self.K.copy()
        Ks[:2] /= s   # pixel i of the subsampled grid is pixel s*i of the full one
        model_depth = self.raycast(T_prev, Ks, (self.shape[0] // s, self.shape[1] // s))
        if (model_depth > 0).mean() < 0.01:
            return TrackResult(False, self.T_world_cam.copy(), 0.0, np.inf,
                               "the model is not in view from the last pose")
        anc = None
        if anchors is not None and len(anchors):
            T_cam_world = np.linalg.inv(T_prev)
            anc = (anchors.origin_cam, anchors.dir_cam,
                   anchors.point_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
        fit = icp_point_to_plane(d[::s, ::s], model_depth, Ks, np.eye(4), self.p.iterations,
                                 self.p.outlier_m, self.p.huber_m, anchors=anc, anchor_share=self.p.anchor_share)
        T_rel, fitness, rmse = fit["T"], fit["fitness"], fit["rmse_m"]
        T_new = T_prev @ T_rel
        step_m = float(np.linalg.norm(T_rel[:3, 3]))
        step_deg = rotation_deg(T_rel[:3, :3])
        reason = ""
        if fitness < self.p.min_fitness:
            reason = f"only {fitness:.0%} of the pixels fit the model"
        elif not np.isfinite(T_rel).all() or fit["weak_dims"] > self.p.max_weak_dims:
            reason = (f"singular alignment ({fit['weak_dims']} of 6 motions unconstrained): too little "
                      "structure or overlap in view")
        elif rmse > self.p.max_rmse_m:
            reason = f"residual {rmse * 1000:.1f} mm is too large"
        elif step_m > self.p.max_step_m or step_deg > self.p.max_step_deg:
            reason = f"implausible jump of {step_m * 100:.1f} cm / {step_deg:.1f} deg in one frame"
        if reason:
            return TrackResult(False, self.T_world_cam.copy(), fitness, rmse, reason, fit["anchor_m"])
        return TrackResult(True, T_new.copy(), fitness, rmse, anchor_m=fit["anchor_m"])

    # ------------------------------------------------------------ integration

    def integrate(self, depth_m: np.ndarray, T_world_cam: np.ndarray | None = None) -> None:
        """Fuse a depth frame (H, W) float32 metres seen from ``T_world_cam`` (default: current pose)."""
        d = self._check_depth(depth_m)
        d = self._image(drop_depth_edges(d, self.p.edge_jump_m) if self.p.edge_jump_m > 0 else d)
        ext = self._extrinsic(self.T_world_cam if T_world_cam is None else T_world_cam)
        blocks = self.vbg.compute_unique_block_coordinates(
            d, self._Kt, ext, 1.0, self.p.depth_max_m, self.p.trunc_voxels)
        self.vbg.integrate(blocks, d, self._Kt, ext, 1.0, self.p.depth_max_m, self.p.trunc_voxels)
        hm = self.vbg.hashmap()
        # key_tensor() is the whole buffer; only the active entries are blocks.
        self._blocks = hm.key_tensor()[hm.active_buf_indices().to(self._o3c.int64)]
        self.n_integrated += 1

    def extract_mesh(self, weight_threshold: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Marching-cubes surface in world coordinates: vertices (V, 3) float32, faces (F, 3) int32."""
        if self.n_integrated == 0:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
        wt = self.p.weight_threshold if weight_threshold is None else weight_threshold
        mesh = self.vbg.extract_triangle_mesh(min(wt, self.n_integrated - 0.5))
        v = mesh.vertex.positions.numpy().astype(np.float32)
        f = mesh.triangle.indices.numpy().astype(np.int32)
        return v, f
