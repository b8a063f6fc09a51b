"""The environment stage (§4.3): mirror ball -> environment map in the board frame.

The environment phase's depth is fused (``geometry.tracking``), the ball is cut out of
the capture box above the board and replaced by its least-squares sphere; a fit residual
above ``max_fit_rms_m`` rejects the capture. Every RGB frame of the phase is then posed
from the depth frame of the same instant, moved onto the ball that frame's depth shows
(``ball_in_depth``), white-calibrated on the circles (§4.2) and
accumulated into the two-square map. A raw GRBG frame adds each pixel to its own channel
only: bilinear demosaicing smears the ball's small, sharp reflections (a lamp) across
neighbouring pixels and colours, which doubled the map's error.

Options (``ctx.settings.options["environment"]``): reuse_exr (a ``*_squares.exr`` two-
square image or an equirectangular EXR from an earlier capture on the same board: used
as-is), max_fit_rms_m (default 2.5 mm), res (default 128), and any FusionParams field
(voxel_m, default 3 mm; centred_tsdf, the exact TSDF, off, unlike the geometry stage: on the
three-materials sweeps it halves the tracked rotations' error at seeds 1 and 2, the map's error at
seeds 0 / 1 / 2 goes from 0.096 / 0.113 / 0.148 to 0.092 / 0.112 / 0.105, but the ball's
centre then reads 0.9-1.1 mm high against 0.57 mm by default: docs/geometry.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Generator

import numpy as np

from ..calib.depth import depth_to_metres, intrinsics
from ..exr import read_exr, write_exr
from ..frames import paired_with_depth
from ..geometry.fusion import fusion_params
from ..geometry.markers import box_mask, crop_mesh
from ..geometry.sphere_fit import SphereFitError, fit_sphere
from ..geometry.tracking import track_sequence
from ..kinect.decode import demosaic_grbg, grbg_channels
from ..session import Progress, StageContext
from ..sphere_map import equirect_to_squares
from .ball_in_depth import T_board_cam_on_ball, ball_points, ball_radius, fit_ball
from .mirror_ball import EnvAccumulator, ball_pixels, equirect, squares_from_image, squares_image
from .white_calib import calibrate, reference_white


@dataclass
class EnvironmentResult:
    env_squares: np.ndarray
    env_equirect: np.ndarray
    env_weight: np.ndarray
    ball_center_board: np.ndarray
    ball_radius_m: float
    fit_rms_m: float
    n_frames: int


def export_exr(result: EnvironmentResult, folder: str | Path) -> tuple[Path, Path]:
    """Write environment_squares.exr ((R, 2R, 3), upper hemisphere left) and
    environment_equirect.exr ((256, 512, 3), for Blender's World; mirror y there)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return (write_exr(folder / "environment_squares.exr", squares_image(result.env_squares)),
            write_exr(folder / "environment_equirect.exr", result.env_equirect))


def load_exr(path: str | Path, res: int = 128) -> EnvironmentResult:
    """An environment from an earlier capture: a ``*_squares.exr`` or an equirectangular EXR."""
    p = Path(path)
    img = read_exr(p)
    if img.ndim != 3:
        raise ValueError(f"{p}: an environment map needs RGB channels, got shape {img.shape}")
    sq = squares_from_image(img) if p.name.endswith("_squares.exr") else equirect_to_squares(img, res)
    return EnvironmentResult(sq, equirect(sq), np.ones(sq.shape[:3], np.float32),
                             np.full(3, np.nan), float("nan"), float("nan"), 0)


def _srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _ball_per_frame(src, meta: dict, pose_at: dict, centre_board: np.ndarray, radius0_m: float,
                    max_shift_m: float) -> Generator[Progress, None, tuple[dict, float]]:
    """The ball's centre (3,) in each tracked depth frame's camera, by time, and the radius
    (:func:`ball_in_depth.ball_radius`). A frame
    whose fit lands farther than max_shift_m from where tracking puts the ball keeps its
    tracked pose."""
    K_d = intrinsics(meta["depth"])
    c_h = np.r_[np.asarray(centre_board, np.float64), 1.0]
    seen: list[tuple[float, np.ndarray, np.ndarray]] = []
    free = []
    for fr in src.frames(phase="environment", streams=("depth",)):
        T_bd = pose_at.get(round(fr.t, 6))
        if T_bd is None:
            continue
        c_pred = (np.linalg.inv(T_bd) @ c_h)[:3]
        P = ball_points(depth_to_metres(fr.data, meta["depth"]), K_d, c_pred, radius0_m)
        free.append(fit_ball(P, c_pred, radius0_m, free_radius=True))
        seen.append((round(fr.t, 6), c_pred, P))
        yield Progress("environment", 0.5, f"frame {fr.i}: ball in depth ({len(P)} pixels)")
    radius_m = ball_radius(free, radius0_m)
    out = {}
    for t, c_pred, P in seen:
        b = fit_ball(P, c_pred, radius_m)
        if b is not None and np.linalg.norm(b.centre_m - c_pred) <= max_shift_m:
            out[t] = b.centre_m
    return out, radius_m


def run_environment(ctx: StageContext) -> Generator[Progress, None, EnvironmentResult | None]:
    opt = lambda k, d: ctx.settings.option("environment", k, d)  # noqa: E731
    reuse = opt("reuse_exr", None)
    if reuse:
        res = load_exr(reuse, int(opt("res", 128)))
        yield Progress("environment", 1.0, f"environment reused from {reuse}")
        return res
    src, meta = ctx.source, ctx.source.meta
    phase = next((p for p in meta.get("phases", []) if p["name"] == "environment"), None)
    if phase is None:
        ctx.warn("the recording has no environment phase (mirror ball): no environment map; "
                 "reuse an earlier capture with the option environment.reuse_exr")
        yield Progress("environment", 1.0, "no environment phase", warnings=list(ctx.warnings))
        return None
    params = fusion_params({"voxel_m": 0.003, **ctx.settings.options.get("environment", {})}, True, "environment")
    log = yield from track_sequence(src, "environment", ("environment",), ("environment",), params)
    for w in log.warnings:
        ctx.warn(w)
    if log.T_board_W is None:
        ctx.warn("no markers found in the environment phase: the environment cannot be put in the board frame")
        yield Progress("environment", 1.0, "no markers", warnings=list(ctx.warnings))
        return None
    V, F = log.kf.extract_mesh()
    T = log.T_board_W
    V = V @ T[:3, :3].T + T[:3, 3]
    V, F = crop_mesh(V, F, box_mask(V, meta["markers"]["box_m"], 0.006))
    try:
        fit = fit_sphere(V, float(opt("max_fit_rms_m", 0.0025)))
    except SphereFitError as e:
        ctx.warn(f"environment capture rejected: {e}")
        yield Progress("environment", 1.0, "ball rejected", warnings=list(ctx.warnings))
        return None
    r_meta = phase.get("ball_radius_m")
    if r_meta and abs(fit.radius_m - r_meta) > 0.1 * r_meta:
        ctx.warn(f"fitted ball radius {fit.radius_m * 1000:.1f} mm differs from the recorded "
                 f"{r_meta * 1000:.1f} mm by more than 10%")
    yield Progress("environment", 0.5, f"ball: radius {fit.radius_m * 1000:.1f} mm, "
                   f"centre {np.round(fit.center * 1000, 1).tolist()} mm, fit {fit.rms_m * 1000:.2f} mm RMS")

    # RGB frames, posed from the tracked depth frame of the same instant.
    pose_at = {round(t, 6): P for t, P in zip(log.times, log.T_board_depth())}
    ball_at, radius_m = yield from _ball_per_frame(src, meta, pose_at, fit.center, fit.radius_m,
                                                   float(opt("max_ball_shift_m", 0.01)))
    K_rgb = intrinsics(meta["rgb"])
    T_depth_rgb = np.asarray(meta["rgb"]["T_depth_rgb"], np.float64)
    T_rgb_depth = np.linalg.inv(T_depth_rgb)
    acc = EnvAccumulator(int(opt("res", 128)))
    n_used, no_white, n_clipped, n_ball = 0, [], 0, 0
    K_depth = intrinsics(meta["depth"])
    # An RGB frame is used only with the depth frame of its instant: that frame gives its pose
    # and tells which circle samples the ball hides.
    for depth, fr in paired_with_depth(src.frames(phase="environment", streams=("depth", "rgb")), "rgb"):
        T_bd = pose_at.get(round(fr.t, 6))
        if T_bd is None:
            continue
        depth_m = depth_to_metres(depth.data, meta["depth"])
        raw = fr.data.ndim == 2
        img = demosaic_grbg(fr.data) if raw else fr.data
        rgb = img.astype(np.float32) / 255.0
        if meta["rgb"].get("transfer") == "srgb":
            rgb = _srgb_to_linear(rgb)
        T_br = T_bd @ T_depth_rgb
        white, _ = reference_white(rgb, T_br, K_rgb, meta["markers"], depth_m=depth_m, K_depth=K_depth,
                                   T_rgb_depth=T_rgb_depth)
        if white is None:
            no_white.append(fr.i)
            continue
        c_depth = ball_at.get(round(fr.t, 6))
        if c_depth is not None:
            T_br = T_board_cam_on_ball(T_br, fit.center, T_rgb_depth[:3, :3] @ c_depth + T_rgb_depth[:3, 3])
        flat, refl, w = ball_pixels(T_br, K_rgb, rgb.shape[:2], fit.center, radius_m)
        if raw:
            ch = grbg_channels(*fr.data.shape).reshape(-1)[flat]
            code = fr.data.reshape(-1)[flat]
            value = code.astype(np.float32) / 255.0
            if meta["rgb"].get("transfer") == "srgb":
                value = _srgb_to_linear(value)
            cal = np.zeros((len(flat), 3), np.float32)
            cal[np.arange(len(flat)), ch] = value / np.asarray(white, np.float32)[ch]
            acc.add(refl, cal, w[:, None] * np.eye(3)[ch])
        else:
            code = img.reshape(-1, 3)[flat].max(1)
            acc.add(refl, calibrate(rgb, white).reshape(-1, 3)[flat], w)
        # A clipped pixel (a lamp) only bounds its radiance from below.
        n_clipped += int((code >= 254).sum())
        n_ball += len(flat)
        n_used += 1
        yield Progress("environment", 0.5 + 0.49 * n_used / max(1, len(pose_at)),
                       f"frame {fr.i}: {len(flat)} ball pixels", preview={"n_frames": n_used})
    if n_clipped > 0.01 * max(n_ball, 1):
        ctx.warn(f"{n_clipped / n_ball:.0%} of the ball's pixels are clipped (the lamps): their radiance is only a "
                 "lower bound; lower the RGB exposure for the mirror-ball capture")
    if no_white:
        ctx.warn(f"{len(no_white)} RGB frame(s) show no white circle and were left out: {no_white[:10]}")
    if n_used == 0:
        ctx.warn("no RGB frame of the environment phase could be used")
        yield Progress("environment", 1.0, "no usable RGB frame", warnings=list(ctx.warnings))
        return None
    sq, wt = acc.squares()
    res = EnvironmentResult(sq, equirect(sq), wt, fit.center.astype(np.float64), float(radius_m),
                            float(fit.rms_m), int(n_used))
    yield Progress("environment", 1.0, f"environment from {n_used} frames, {(wt > 0).mean():.0%} of the sphere seen",
                   warnings=list(ctx.warnings))
    return res
