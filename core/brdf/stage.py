"""The reflectance stage (paper §5.1-5.2): IR frames -> BRDF cut -> clusters and Ward alpha.

Consumes the depth+IR pairs of phase "reflectance" and the geometry stage's points and
poses. Each pair is registered to the points (``project_visible``), converted to
reflectance with the IR calibration (the "calibrate" stage's result, with its emitter
gain map divided out when option emitter_gain asks; else gamma = 0.9 and a background
estimated from unlit pixels) and fused into the leaf HBSABs in one
jitted call. The cut, clusters and alphas are refreshed for the live preview once at
least ``refresh_every`` frames (default 10) and ``refresh_s`` seconds of the recording
(default 1.0) have passed since the last refresh: a refresh costs 0.1-0.5 s at 100k points,
and the recording's clock (not the wall clock) keeps the refreshes, and so the result's
label numbering, the same in batch and live runs. The result is a fresh refresh after the
last frame. Every COVERAGE_EVERY frames the preview carries ``"coverage"``, the IR samples
per point so far, and ``"samples"``, their sum. The leaf buffers are checkpointed every ``checkpoint_every`` frames and
when the stage is cancelled, so that it can resume.

Options (``settings.options["reflectance"]``): res, min_leaf, bistatic, diffuse,
w_min, min_cos, refresh_every, refresh_s, checkpoint_every, the reliability thresholds
min_weight / min_coverage / w_entry, smooth and profile_max_deg (:class:`.brdf_cut.CutConfig`),
and edge_px / edge_jump_m: no sample is read within
``edge_px`` pixels (default 5; 0: everywhere) of a depth hole or of a jump over
``edge_jump_m`` (2 cm). There a pose or surface error of a pixel moves the sample off the
object, where the depth test drops it, or onto it, where it is kept: the kept ones, nearer
the object's middle, are brighter, which lifts the grazing values and reads a broad lobe
narrow (docs/reflectometry.md, "Samples off the depth edges"). emitter_gain (default
EMITTER_GAIN): divide the calibration's emitter gain map out of each sample.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generator

import jax.numpy as jnp
import numpy as np

from ..calib.depth import depth_to_metres, intrinsics
from ..calib.emitter_gain import ray_depths
from ..calib.ir_noise import background_from_unlit
from ..frames import paired_with_depth
from ..geometry.fusion import drop_depth_edges
from ..geometry.registration import project_visible
from ..session import Progress, StageContext
from . import brdf_cut, hbsab
from .fit import ALPHA_MAX, ALPHA_MIN, FitConfig
from .fusion import fuse_frame, padded_length

STAGE = "reflectance"
DEFAULT_GAMMA = 0.9
SATURATED = 1023
COVERAGE_EVERY = 4     # frames: 7.5 Hz at 30 fps, what the live view refreshes at
# Divide the calibration's emitter gain map out of each sample (docs/reflectometry.md, "The
# emitter's gain map"). With it, a buffer that holds only a lobe's far tail is flat up to small
# trends (a pedestal, albedo texture), which would read as a confident lobe: only units that saw
# a half vector within PROFILE_MAX_DEG of their normal label themselves (CutConfig.profile_max_deg).
EMITTER_GAIN = True
PROFILE_MAX_DEG = 10.0
# The alpha_sigma of a cluster whose samples do not determine alpha (a singular Gauss-Newton
# matrix, e.g. no usable entry): the width of alpha's whole admissible range, i.e. nothing
# is known beyond the range. Such a cluster also has fit_ok False.
ALPHA_SIGMA_UNDETERMINED = float(ALPHA_MAX - ALPHA_MIN)


@dataclass
class ReflectanceResult:
    """Clusters and Ward roughness (docs/architecture.md), plus the BRDF cut's buffers.

    labels (N,) int32; alpha, alpha_sigma, fit_rms (K,) float32, all finite (an undetermined
    sigma is ALPHA_SIGMA_UNDETERMINED); n_samples (K,) int64; fit_ok (K,) bool (False: alpha
    is not a measurement, see ``messages``); rho_s_ir, diffuse_ir (K,) in the buffers' relative units;
    leaf_sums (L, res^2, NCH) float32, leaf_of_point (N,) int32 and leaf_diffuse (L,) the
    diffuse level taken out of each leaf before pooling ((0,): none); for :mod:`.refine` to
    refit as the stage fitted, leaf_pool (L,) float32 the weight of each leaf's buffer in its
    cluster's fit ((0,): every leaf whole), cut_leaf_lo / cut_leaf_hi (C,) int32 the leaf
    ranges of the cut's nodes, and the cut's alpha_fit and shared_min_alpha
    (:class:`.brdf_cut.CutConfig`; a result saved before these were kept reads as "pooled"
    over every leaf); the settings the fit used (res, bistatic, diffuse, w_min, percentile)
    and the IR calibration (gamma, background, and whether the emitter's gain map was
    divided out: emitter_gain).
    """

    labels: np.ndarray
    alpha: np.ndarray
    alpha_sigma: np.ndarray
    fit_rms: np.ndarray
    n_samples: np.ndarray
    fit_ok: np.ndarray
    rho_s_ir: np.ndarray
    diffuse_ir: np.ndarray
    leaf_sums: np.ndarray
    leaf_of_point: np.ndarray
    leaf_diffuse: np.ndarray
    leaf_pool: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    cut_leaf_lo: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    cut_leaf_hi: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    alpha_fit: str = "pooled"
    shared_min_alpha: float = brdf_cut.CutConfig.shared_min_alpha
    res: int = 32
    bistatic: bool = True
    diffuse: str = "fit"
    w_min: float = 2.0
    percentile: float = 5.0
    gamma: float = DEFAULT_GAMMA
    background: float = 0.0
    emitter_gain: bool = False
    n_frames: int = 0
    messages: list = field(default_factory=list)

    @classmethod
    def from_clusters(cls, cl: brdf_cut.Clusters, tree: brdf_cut.CutTree, leaf_sums: np.ndarray,
                      cut: brdf_cut.CutConfig, fit_cfg: FitConfig, **rest) -> "ReflectanceResult":
        """The result of the clustering ``cl`` of ``tree``'s leaf buffers (L, E, NCH), made
        with ``cut`` and ``fit_cfg``; rest: gamma, background, emitter_gain, n_frames, messages."""
        return cls(
            labels=cl.labels.astype(np.int32), alpha=cl.alpha, alpha_sigma=determined_sigma(cl.alpha_sigma),
            fit_rms=cl.rms, n_samples=cl.n_samples, fit_ok=cl.ok, rho_s_ir=cl.rho_s, diffuse_ir=cl.diffuse,
            leaf_sums=np.asarray(leaf_sums), leaf_of_point=tree.leaf_of_point,
            leaf_diffuse=cl.leaf_diffuse if cl.leaf_diffuse is not None else np.zeros(0, np.float32),
            leaf_pool=cl.leaf_pool if cl.leaf_pool is not None else np.zeros(0, np.float32),
            cut_leaf_lo=tree.leaf_lo[cl.cut].astype(np.int32), cut_leaf_hi=tree.leaf_hi[cl.cut].astype(np.int32),
            alpha_fit=cut.alpha_fit, shared_min_alpha=float(cut.shared_min_alpha),
            res=int(round(np.asarray(leaf_sums).shape[1] ** 0.5)), bistatic=fit_cfg.bistatic,
            diffuse=fit_cfg.diffuse, w_min=fit_cfg.w_min, percentile=fit_cfg.percentile, **rest)

    def fit_config(self) -> FitConfig:
        return FitConfig(w_min=self.w_min, diffuse=self.diffuse, percentile=self.percentile,
                         bistatic=bool(self.bistatic))


def highlight_seen_leaves(leaf_sums: np.ndarray | None, w_min: float, max_deg: float = PROFILE_MAX_DEG
                          ) -> np.ndarray | None:
    """(L,) bool: the leaves whose buffer (leaf_sums (L, E, NCH)) saw a half vector within
    ``max_deg`` of its normal. Their points' cluster and alpha rest on their own highlight.
    Elsewhere they were voted from neighbours: on a ball standing on the board, the part
    that faces down never shows its highlight to a sensor that keeps the circles in view.
    None without buffers (a result saved without them)."""
    sums = np.asarray(leaf_sums if leaf_sums is not None else np.zeros(0))
    if sums.ndim != 3 or len(sums) == 0:
        return None
    return hbsab.closest_half_angle_deg(sums, w_min) < max_deg


@dataclass(frozen=True)
class _Options:
    res: int
    min_leaf: int
    bistatic: bool
    diffuse: str
    w_min: float
    min_cos: float
    edge_px: int
    edge_jump_m: float
    emitter_gain: bool
    refresh_every: int
    refresh_s: float
    checkpoint_every: int
    cut: brdf_cut.CutConfig


def _options(ctx: StageContext) -> _Options:
    o = lambda k, d: ctx.settings.option(STAGE, k, d)  # noqa: E731
    res = int(o("res", 32))
    hbsab.HbsabConfig(res=res, min_cos=float(o("min_cos", 0.15)))  # validates
    cut = brdf_cut.CutConfig(min_leaf=int(o("min_leaf", 32)), w_entry=float(o("w_entry", 2.0)),
                             min_weight=float(o("min_weight", 200.0)),
                             min_coverage=float(o("min_coverage", 0.5)),
                             smooth=float(o("smooth", brdf_cut.CutConfig.smooth)),
                             profile_max_deg=float(o("profile_max_deg", PROFILE_MAX_DEG)),
                             seed=int(ctx.settings.seed))
    edge_px, edge_jump_m = int(o("edge_px", 5)), float(o("edge_jump_m", 0.02))
    if not 0 <= edge_px <= 50:
        raise ValueError(f"option reflectance.edge_px={edge_px}: must be between 0 and 50 pixels")
    if not edge_jump_m > 0:
        raise ValueError(f"option reflectance.edge_jump_m={edge_jump_m}: must be a depth jump above 0 m")
    emitter_gain = ctx.settings.flag(STAGE, "emitter_gain", EMITTER_GAIN)
    return _Options(res, cut.min_leaf, bool(o("bistatic", True)), str(o("diffuse", "fit")),
                    float(o("w_min", 2.0)), float(o("min_cos", 0.15)), edge_px, edge_jump_m, emitter_gain,
                    max(1, int(o("refresh_every", 10))),
                    max(0.0, float(o("refresh_s", 1.0))), max(1, int(o("checkpoint_every", 30))), cut)


def _expected_frames(frame_times: np.ndarray, t0: float, gap_s: float = 1.0) -> int:
    """Tracked frames in the run of frame times (no gap over gap_s) that contains t0."""
    t = np.sort(np.asarray(frame_times, np.float64))
    if len(t) == 0:
        return 1
    k = int(np.clip(np.searchsorted(t, t0), 0, len(t) - 1))
    gaps = np.flatnonzero(np.diff(t) > gap_s)
    lo = gaps[gaps < k].max() + 1 if (gaps < k).any() else 0
    hi = gaps[gaps >= k].min() + 1 if (gaps >= k).any() else len(t)
    return max(1, hi - lo)


def run_reflectance(ctx: StageContext) -> Generator[Progress, None, ReflectanceResult | None]:
    geo = ctx.results.get("geometry")
    if geo is None:
        raise ValueError("reflectance: the geometry stage's result is missing (run geometry first)")
    meta = ctx.source.meta
    phases = [p.get("name") for p in meta.get("phases", [])]
    if STAGE not in phases:
        msg = "the recording has no reflectance phase: IR clustering and roughness are skipped"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    opt = _options(ctx)
    fit_cfg = FitConfig(w_min=opt.w_min, diffuse=opt.diffuse, bistatic=opt.bistatic)
    points = np.asarray(geo.points_board, np.float32)
    normals = np.asarray(geo.normals_board, np.float32)
    tree = brdf_cut.build_tree(points, normals, opt.cut)
    pose_of = {int(i): k for k, i in enumerate(np.asarray(geo.frame_ids))}
    T_all = np.asarray(geo.T_board_depth, np.float64)
    K_ir, K_d = intrinsics(meta["ir"]), intrinsics(meta["depth"])
    e_depth = np.asarray(meta.get("emitter", {}).get("position_in_depth_m", [0.075, 0.0, 0.0]), np.float64)

    calib = ctx.results.get("calibrate")
    gamma = float(getattr(calib, "gamma", DEFAULT_GAMMA)) if calib is not None else DEFAULT_GAMMA
    bg = float(calib.background) if calib is not None else None
    gain_map = calib.gain_map() if calib is not None and opt.emitter_gain else None

    ck = ctx.checkpoint or {}
    n_pts = len(points)
    resumed = "leaf_sums" in ck and tuple(ck["leaf_sums"].shape) == (tree.n_leaves, opt.res ** 2, hbsab.NCH)
    leaf_sums = jnp.asarray(ck["leaf_sums"] if resumed else hbsab.empty(tree.n_leaves, opt.res))
    if resumed and bg is None and ck.get("background") is not None:
        bg = float(ck["background"])
    start = int(ck.get("next_frame", 0)) if resumed else 0
    n_frames = int(ck.get("n_frames", 0)) if resumed else 0
    # the last refresh: frames fused and recording time then
    refreshed_n = int(ck.get("refreshed_n", 0)) if resumed else 0
    refreshed_t = float(ck.get("refreshed_t", -np.inf)) if resumed else -np.inf
    coverage = np.array(ck["coverage"], np.int32) if resumed and "coverage" in ck else np.zeros(len(points), np.int32)
    pts_j = jnp.asarray(points)
    frames_j = jnp.asarray(hbsab.local_frames(normals))
    leaf_j = jnp.asarray(tree.leaf_of_point)
    idx_p = np.zeros(n_pts, np.int32)
    cnt_p = np.zeros(n_pts, np.float32)
    val_p = np.zeros(n_pts, bool)
    gain_p = np.ones(n_pts, np.float32)
    clusters: brdf_cut.Clusters | None = None
    expected = None
    warned: set[str] = set()
    # Without any calibration the calibrate stage has said so already.
    if opt.emitter_gain and gain_map is None and calib is not None:
        msg = ("option reflectance.emitter_gain: the IR calibration has no emitter gain map (calibrate it with "
               "calibrate.emitter_gain on): the samples keep the emitter's speckle")
        ctx.warn(msg)
        warned.add(msg)
    next_frame = start

    def snapshot(restart: bool, last: bool = False) -> brdf_cut.Clusters:
        return brdf_cut.refresh(tree, np.asarray(leaf_sums), ctx.settings.n_clusters, opt.cut, fit_cfg,
                                prev=clusters, restart=restart, last=last)

    def shown(cl: brdf_cut.Clusters) -> dict:
        # What a refresh sends the live view: the labels, the alphas, and where each point's
        # own highlight was seen (elsewhere its label is voted).
        return {"labels": cl.labels, "alpha": cl.alpha.tolist(),
                "highlight": highlight_seen_leaves(leaf_sums, fit_cfg.w_min)[tree.leaf_of_point]}

    def checkpoint() -> None:
        # A copy: a numpy view of the jax buffer, donated by the next fuse_frame, made the
        # sums differ from run to run (100k points, 40 pairs: 0.08% of the entries, by up to 7%
        # of the largest sum).
        ctx.save_checkpoint({"leaf_sums": np.array(leaf_sums), "next_frame": next_frame,
                             "n_frames": n_frames, "background": bg, "refreshed_n": refreshed_n,
                             "refreshed_t": refreshed_t, "coverage": coverage.copy()})

    try:
        for depth_fr, ir_fr in paired_with_depth(ctx.source.frames(STAGE, ("depth", "ir"), start=start)):
            next_frame = max(depth_fr.i, ir_fr.i) + 1
            k = pose_of.get(int(depth_fr.i))
            if expected is None:
                expected = _expected_frames(geo.frame_times, depth_fr.t)
            if k is None:
                yield Progress(STAGE, min(0.99, n_frames / expected), f"frame {depth_fr.i}: not tracked, skipped")
                continue
            depth_m = depth_to_metres(depth_fr.data, meta["depth"])
            ir = np.asarray(ir_fr.data)
            if bg is None:
                bg, how = background_from_unlit(ir, depth_m, K_ir, K_d)
                msg = f"no IR calibration: gamma {gamma:g} and background {bg:.1f} counts {how}"
                ctx.warn(msg)
                warned.add(msg)
            T = T_all[k]
            seen_m = drop_depth_edges(depth_m, opt.edge_jump_m, opt.edge_px) if opt.edge_px else depth_m
            idx, pix = project_visible(points, normals, T, K_ir, ir.shape, depth_m=seen_m, K_depth=K_d,
                                       min_cos=opt.min_cos)
            c = ir[pix[:, 1], pix[:, 0]].astype(np.float32)
            m = len(idx)
            n_pad = padded_length(m, n_pts)
            idx_p[:m], cnt_p[:m], val_p[:m] = idx, c, True
            val_p[m:n_pad] = False
            coverage[idx] += 1         # idx is unique
            emitter = T[:3, :3] @ e_depth + T[:3, 3]
            if gain_map is not None:
                z = ray_depths(depth_m, pix, K_ir, K_d, (points[idx] - T[:3, 3]) @ T[:3, 2])
                gain_p[:m] = gain_map.at(gain_map.grid.cells_of_pixels(pix, z, K_ir, e_depth))
            leaf_sums = fuse_frame(leaf_sums, pts_j, frames_j, leaf_j, jnp.asarray(idx_p[:n_pad]),
                                   jnp.asarray(cnt_p[:n_pad]), jnp.asarray(val_p[:n_pad]),
                                   jnp.asarray(T[:3, 3], jnp.float32),
                                   jnp.asarray(emitter, jnp.float32), jnp.float32(bg), jnp.float32(gamma),
                                   res=opt.res, min_cos=opt.min_cos, bistatic=opt.bistatic, saturation=SATURATED,
                                   gain=None if gain_map is None else jnp.asarray(gain_p[:n_pad]))
            n_frames += 1
            frac = min(0.99, n_frames / expected)
            if n_frames % opt.checkpoint_every == 0:
                checkpoint()
            if n_frames - refreshed_n >= opt.refresh_every and depth_fr.t - refreshed_t >= opt.refresh_s:
                refreshed_n, refreshed_t = n_frames, float(depth_fr.t)
                clusters = snapshot(restart=clusters is None or clusters.k < ctx.settings.n_clusters)
                yield Progress(STAGE, frac, _summary(clusters, n_frames),
                               preview={**shown(clusters), **_coverage(coverage)},
                               warnings=list(clusters.messages))
            else:
                yield Progress(STAGE, frac, f"fused IR frame {ir_fr.i} ({m} points seen)",
                               preview=_coverage(coverage) if n_frames % COVERAGE_EVERY == 0 else {})
    except GeneratorExit:      # cancelled at a yield, where the state is whole: keep what was fused
        checkpoint()
        raise

    if n_frames == 0:
        msg = "the reflectance phase has no tracked depth+IR pairs: nothing to fuse"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    clusters = snapshot(restart=True, last=True)
    messages = list(clusters.messages) + unfitted_messages(clusters.ok, clusters.n_samples, clusters.messages)
    for msg in messages:
        ctx.warn(msg)
    yield Progress(STAGE, 1.0, _summary(clusters, n_frames),
                   preview=shown(clusters),
                   warnings=messages)
    return ReflectanceResult.from_clusters(clusters, tree, leaf_sums, opt.cut, fit_cfg, gamma=gamma,
                                           background=float(bg), n_frames=n_frames,
                                           emitter_gain=gain_map is not None,
                                           messages=messages + sorted(warned))


def _coverage(coverage: np.ndarray) -> dict:
    """The preview's ``coverage`` (a copy of the IR samples per point, (N,) int32) and ``samples``."""
    return {"coverage": coverage.copy(), "samples": int(coverage.sum())}


def determined_sigma(alpha_sigma: np.ndarray) -> np.ndarray:
    """alpha_sigma (K,) with each undetermined (non-finite) value set to ALPHA_SIGMA_UNDETERMINED."""
    s = np.asarray(alpha_sigma, np.float32)
    return np.where(np.isfinite(s), s, np.float32(ALPHA_SIGMA_UNDETERMINED)).astype(np.float32)


def unfitted_messages(ok: np.ndarray, n_samples: np.ndarray, have: list[str]) -> list[str]:
    """A message for each cluster without a holding fit that ``have`` does not name yet."""
    return [f"cluster {j}: too few IR samples to fit alpha ({int(n_samples[j])} usable entries): "
            "its roughness is undetermined; scan it from more angles"
            for j in np.flatnonzero(~np.asarray(ok, bool)) if not any(m.startswith(f"cluster {j}:") for m in have)]


def _summary(cl: brdf_cut.Clusters, n_frames: int) -> str:
    parts = [f"{a:.3f}" if ok else "?" for a, ok in zip(cl.alpha, cl.ok)]
    rel = int(cl.cut_reliable.sum())
    return f"{n_frames} IR frames; {cl.k} cluster(s), alpha {' / '.join(parts)}; {rel}/{len(cl.cut)} cut nodes reliable"
