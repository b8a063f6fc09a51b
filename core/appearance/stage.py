"""The albedo stage (paper §5.3): rho_d per point, then rho_s per cluster, from RGB frames.

Pass 1 registers every calibrated RGB pixel of the "albedo" phase to its sample point
and feeds L / D into the point's histograms (:mod:`.rho_d`); rho_d is their 10th
percentile. Pass 2 goes over the frames again with rho_d fixed and accumulates the
least-squares sums of eq. 8 per cluster (:mod:`.rho_s`). Option ``refine`` (default 1)
adds that many alternations: rho_d again from (L - S rho_s) / D, then rho_s again. With
the highlights taken out, those rho_d passes read a trimmed mean, the mean between the
``refine_trim`` and 1 - ``refine_trim`` quantiles (default 0.25, the interquartile mean;
0.5 is the median, the default until session 7): a low percentile guards against
highlights, and once they are gone it only reads the noise's low tail (biased low, the
more so the fewer frames saw the point), and the median uses fewer of the samples. One
alternation is the default because it measured better on every virtual-Kinect scene
(docs/appearance.md): rho_d RMSE 0.049 -> 0.030 (three materials), 0.060 -> 0.025 (Fig. 7
ball), 0.075 -> 0.058 (Spot); a second one changes rho_d by < 0.001.

A rho_s pass after the first weighs each sample by Tukey's biweight of its residual
against the previous pass's model, relative to the predicted radiance (``robust_k``,
default 1.0: a sample off by the whole prediction counts 0; 0 turns it off). Sharp
highlights of points labelled into a broad-lobe cluster otherwise pull that cluster's
rho_s up: the worst cluster's error 49 % -> 33 % (three materials), 23 % -> 21 % (Spot).
With refinement, a second rho_s pass runs before the first refined rho_d, so that what
the refinement takes out is a robust rho_s: the first one read the three-materials rough
cluster 0.24-0.25 for 0.15, and the refined rho_d under it low (passes: rho_d, rho_s,
rho_s, then rho_d, rho_s per alternation). The pass costs 1024 S per frame, a tenth of
a refined rho_d pass.

rho_s is the "within" estimate by default (option ``rho_s_fit``; :mod:`.rho_s`): from how
each point's radiance changes with the view, with rho_d free per point, so that rho_d's
bias does not reach it; "pooled" is the paper's eq. 8 with rho_d fixed.

Per frame in pass 2 each visible point is drawn with its cluster's rate (``even_rates``: the
share that makes pass 1's average frame draw DRAW_FILL of ``rho_s_samples``, default
RHO_S_SAMPLES = 1024, the clusters as evenly filled as their sizes allow), with the frame
index as seed, at most ``rho_s_samples`` in a frame; S is evaluated for those only, so the
integrator's cost per frame is bounded. A rate, not a count: a fixed count per frame weighs
most the frames that show little of a cluster, the grazing views of it, where the samples
change least with the view;
on the saved Fig. 7 session its down-facing alpha 0.22 cluster read rho_s 44.8 % low with 1024
a frame and 29.9 % with the rate (docs/accuracy.md). D is evaluated once per point.

Option ``rgb_labels`` (a margin, default 0: off) adds a labels pass and a last rho_s pass: the
points whose IR label was a guess are labelled from their RGB samples where one cluster's lobe
explains them clearly better than the others (:mod:`.rgb_labels`; at most
``rgb_label_samples`` points a frame, default RGB_LABEL_SAMPLES, each with S for every
cluster). The result's ``labels`` are then those, and the asset uses them.

A sample's R, G and B are read from the raw GRBG mosaic, not from the demosaiced image: each
is the mean of that colour's photosites around where the point projects, with Gaussian weights
of ``photosite_sigma_px`` (default 0.7 px; 0 takes the nearest photosite) on their distance
(option ``photosites``, default "rgb", names the channels read so; "" reads the demosaiced
image's nearest pixel, the default until session 14). The bilinear demosaic read at the nearest
pixel averages a colour's photosites up to 1.9 px from the point, with weights set by which pixel
of the pattern is nearest, and rounds the result to 8 bits. The Gaussian weights have about
its noise and a 10 % smaller second moment (:func:`~appfusion.core.kinect.decode.photosite_means`),
and measured better on every preset: three-materials' worst channel 0.0296 / 0.0315 / 0.0310 ->
0.0273 / 0.0286 / 0.0288 at seeds 0 / 1 / 2 (docs/appearance.md, "Photosites"). Frames that
come demosaiced (RGB, not a mosaic) are read as they are.

Options (``Settings.options["albedo"]``): rho_s_samples, rho_s_fit, refine, percentile (default
0.1, the paper's), refine_trim, robust_k, min_cos (grazing samples rejected, default 0.3),
photosites, photosite_sigma_px, rgb_labels, rgb_label_samples, checkpoint_every (frames, default 20).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Generator

import numpy as np

from ..calib.depth import depth_to_metres, intrinsics
from ..frames import paired_with_depth
from ..geometry.registration import nearest_pixel, project_visible
from ..kinect.decode import demosaic_grbg, photosite_means
from ..lighting.white_calib import SATURATED, reference_white
from ..session import Progress, StageContext
from ..shading.integrator import make_integrator
from .rho_d import RhoDHistogram
from .rgb_labels import LabelSums, relabel
from .rho_s import ESTIMATORS, MIN_WITHIN_POINTS, RHO_S_MAX, RhoSSums, biweight, standard_error

STAGE = "albedo"
RHO_S_SAMPLES = 1024
# The channels a sample reads from the raw mosaic's photosites of their colour, ...
PHOTOSITES = "rgb"
# ... averaged around the projection with Gaussian weights of this width (0: the nearest one).
PHOTOSITE_SIGMA_PX = 0.7
# A cluster's rho_s is reported uncertain above this relative standard error. On the saved
# sessions (three presets x 3 seeds) it flags the regions the sweep never shows a highlight:
# fig7's down-facing band at every seed (12-24 %, rho_s 30-65 % off) and spot's hooves at seed 2
# (5.9 %, 77 % off; at seed 0 they read 0.017 +- 0.001, under RHO_S_NOTICEABLE); every other
# cluster reads 0.5-3.8 %, rho_s at most 22 % off.
RHO_S_UNCERTAIN = 0.05
RHO_S_NOTICEABLE = 0.05
# The labels pass evaluates S for every cluster: this many points a frame (all of them in the
# virtual Kinect's frames; at 8192, fewer reach the margin: three-materials' labels 0.938, not 0.945).
RGB_LABEL_SAMPLES = 40_000
# The rates make pass 1's average frame draw this share of the per-frame budget, which caps
# every frame (S in one block of it): a frame showing a third more than the average still
# draws at the rates, and only busier ones are cut back.
DRAW_FILL = 0.75
# The live preview (a percentile over the whole histogram: ~0.1 s at 100k points) is spaced to
# take at most this share of the time; it never changes the result.
PREVIEW_SHARE = 0.2


@dataclass
class AlbedoResult:
    rho_d: np.ndarray          # (N, 3) float32, 0 where unseen
    seen_count: np.ndarray     # (N,) int32 frames that gave the point a sample
    rho_s: np.ndarray          # (K, 3) float32
    rho_s_count: np.ndarray    # (K,) int64 samples in eq. 8
    rho_s_rms: np.ndarray      # (K,) float32 residual of eq. 7
    n_clamped: np.ndarray      # (K,) int32 channels clamped to the physical range
    integrator: str
    n_saturated: int = 0       # samples dropped as saturated
    n_no_reference: int = 0    # samples dropped, frame without marker reference
    n_frames: int = 0
    # (K,) bool: rho_s is the within-point estimate (else eq. 8's, see :mod:`.rho_s`)
    rho_s_within: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    # (N,) int32 the labels rho_s is for when ``rgb_labels`` relabelled (else empty: the
    # reflectance stage's), and how many points the RGB frames moved
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    n_relabelled: int = 0
    # (K, 3) float32 one standard error of rho_s (:func:`.rho_s.standard_error`), RHO_S_MAX
    # where nothing determines it ((0, 3): a result from before it was kept)
    rho_s_sigma: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


def linear_lut(meta: dict) -> np.ndarray:
    """(256,) float32: the linear value in [0, 1] of each 8-bit code, per ``rgb.transfer``.

    Frames are converted by look-up at the registered pixels only, not as whole images.
    """
    x = np.arange(256, dtype=np.float32) / 255.0
    if meta["rgb"].get("transfer", "linear") == "srgb":
        x = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    return x


def _rgb8(fr) -> np.ndarray:
    """The frame as (H, W, 3) uint8 RGB (a GRBG mosaic is demosaiced)."""
    return demosaic_grbg(fr.data) if fr.data.ndim == 2 else np.asarray(fr.data)


class _Frames:
    """Everything needed to turn one frame pair into registered samples."""

    def __init__(self, ctx: StageContext, geo, min_cos: float, photosites: str = PHOTOSITES,
                 photosite_sigma_px: float = PHOTOSITE_SIGMA_PX):
        if set(photosites) - set("rgb"):
            raise ValueError(f"albedo option photosites={photosites!r}: must name channels among 'r', 'g', 'b' "
                             "(\"\" reads the demosaiced image)")
        meta = ctx.source.meta
        self.meta = meta
        self.K_rgb, self.K_depth = intrinsics(meta["rgb"]), intrinsics(meta["depth"])
        self.T_depth_rgb = np.asarray(meta["rgb"]["T_depth_rgb"], np.float64)
        self.T_rgb_depth = np.linalg.inv(self.T_depth_rgb)
        self.shape = (int(meta["rgb"]["height"]), int(meta["rgb"]["width"]))
        self.pose = {int(i): T for i, T in zip(geo.frame_ids, geo.T_board_depth)}
        self.P = np.asarray(geo.points_board, np.float32)
        self.N = np.asarray(geo.normals_board, np.float32)
        self.min_cos = min_cos
        # the channels read from the mosaic, not the demosaiced image
        self.photosites = tuple("rgb".index(c) for c in sorted(set(photosites)))
        self.from_image = tuple(ch for ch in range(3) if ch not in self.photosites)
        if not (photosite_sigma_px == 0 or photosite_sigma_px >= 0.2):
            raise ValueError(f"albedo option photosite_sigma_px={photosite_sigma_px}: must be 0 (the nearest "
                             "photosite) or at least 0.2")
        self.photosite_sigma_px = float(photosite_sigma_px)
        self.lut = linear_lut(meta)

    def samples(self, depth_fr, rgb_fr):
        """-> (idx (M,), L (M, 3) calibrated, eye (3,) the RGB camera's centre in the board frame,
        counts dict) or None when the pose is unknown. Directions to the camera are left to
        :meth:`view_dirs`: pass 2 needs them for its drawn samples only."""
        T_bd = self.pose.get(int(depth_fr.i))
        if T_bd is None:
            return None
        T_br = T_bd @ self.T_depth_rgb
        rgb8 = _rgb8(rgb_fr)
        depth_m = depth_to_metres(depth_fr.data, self.meta["depth"])
        idx, uv = project_visible(self.P, self.N, T_br, self.K_rgb, self.shape, depth_m=depth_m,
                                  K_depth=self.K_depth, T_cam_depth=self.T_rgb_depth, min_cos=self.min_cos,
                                  subpixel=True)
        pix = nearest_pixel(uv)
        codes = rgb8.reshape(-1, 3)[pix[:, 1] * rgb8.shape[1] + pix[:, 0]]
        if rgb_fr.data.ndim == 2 and self.photosites:
            # only the channels the photosites leave to the image are looked up there
            L = np.empty(codes.shape, np.float32)
            L[:, self.photosites] = photosite_means(rgb_fr.data, uv, self.photosites, self.photosite_sigma_px, self.lut)
            if self.from_image:
                L[:, self.from_image] = self.lut[codes[:, self.from_image]]
        else:
            L = self.lut[codes]
        white, _ = reference_white(rgb8, T_br, self.K_rgb, self.meta["markers"], lut=self.lut, depth_m=depth_m,
                                   K_depth=self.K_depth, T_rgb_depth=self.T_rgb_depth)
        if white is None:
            return idx[:0], L[:0], T_br[:3, 3].astype(np.float32), {"no_reference": len(idx), "saturated": 0}
        # The look-up is monotone, so a sample's brightest channel is that of its largest code.
        # Column by column: numpy reduces a 3-long axis 10x slower.
        top = np.maximum(np.maximum(codes[:, 0], codes[:, 1]), codes[:, 2])
        ok = np.flatnonzero(self.lut[top] < SATURATED)
        n_sat = len(idx) - len(ok)
        if n_sat:
            idx, L = idx[ok], L[ok]
        L /= white
        return idx, L, T_br[:3, 3].astype(np.float32), {"no_reference": 0, "saturated": n_sat}

    def view_dirs(self, idx: np.ndarray, eye: np.ndarray) -> np.ndarray:
        """Unit directions (M, 3) from the points idx (M,) to the camera centre eye (3,)."""
        wo = eye - self.P[idx]
        wo /= np.sqrt(wo[:, 0] ** 2 + wo[:, 1] ** 2 + wo[:, 2] ** 2)[:, None]
        return wo


def run_albedo(ctx: StageContext) -> Generator[Progress, None, AlbedoResult | None]:
    geo = ctx.results.get("geometry")
    refl = ctx.results.get("reflectance")
    env = ctx.results.get("environment")
    if env is None or geo is None or refl is None:
        ctx.warn("albedo: needs the environment, geometry and reflectance results; run those stages first")
        yield Progress(STAGE, 1.0, "skipped: no environment lighting captured")
        return None
    if not any(p.get("name") == STAGE for p in ctx.source.meta.get("phases", [])):
        ctx.warn("albedo: the recording has no 'albedo' phase; nothing to do")
        yield Progress(STAGE, 1.0, "skipped: no albedo phase in the recording")
        return None
    opt = lambda k, d: ctx.settings.option(STAGE, k, d)  # noqa: E731
    budget = int(opt("rho_s_samples", RHO_S_SAMPLES))
    refine = int(opt("refine", 1))
    q = float(opt("percentile", 0.1))
    trim = float(opt("refine_trim", 0.25))
    robust_k = float(opt("robust_k", 1.0))
    estimator = str(opt("rho_s_fit", "within"))
    if estimator not in ESTIMATORS:
        raise ValueError(f"albedo option rho_s_fit={estimator!r}: must be one of {ESTIMATORS}")
    if not 0.0 < q < 1.0:
        raise ValueError(f"albedo option percentile={q}: must be between 0 and 1")
    if not 0.0 <= trim <= 0.5:
        raise ValueError(f"albedo option refine_trim={trim}: must be between 0 and 0.5")
    every = int(opt("checkpoint_every", 20))
    rgb_margin = float(opt("rgb_labels", 0.0))
    label_cap = int(opt("rgb_label_samples", RGB_LABEL_SAMPLES))
    if rgb_margin < 0:
        raise ValueError(f"albedo option rgb_labels={rgb_margin}: must be >= 0 (0: off)")
    labels_ir = np.asarray(refl.labels, np.int32)
    alpha = np.asarray(refl.alpha, np.float32)
    n_pts = len(labels_ir)
    if len(geo.points_board) != n_pts:
        raise ValueError(f"albedo: reflectance labels ({n_pts}) and geometry points "
                         f"({len(geo.points_board)}) disagree")
    integ = make_integrator(ctx.settings.integrator, np.asarray(env.env_squares), alpha)
    frames = _Frames(ctx, geo, float(opt("min_cos", 0.3)), str(opt("photosites", PHOTOSITES)),
                     float(opt("photosite_sigma_px", PHOTOSITE_SIGMA_PX)))
    D = np.asarray(integ.diffuse(frames.N), np.float32)
    n_total = sum(1 for fr in ctx.source.frames(STAGE, ("rgb",)))
    # A robust rho_s pass comes before the first refinement: that rho_s sets what the refined
    # rho_d takes out, and the first rho_s, with no model to weigh against, is not robust.
    passes = ["rho_d", "rho_s"] + (["rho_s"] if refine and robust_k > 0 else []) + ["rho_d", "rho_s"] * refine
    if rgb_margin > 0:
        passes += ["labels", "rho_s"]

    ck = ctx.checkpoint or {}
    if "sy" in ck and any(name not in ck for name in (*RhoSSums.__dataclass_fields__, "cluster_counts", "labels_now")):
        ctx.warn("albedo: the checkpoint predates the per-point rho_s sums, the per-cluster draw rates or the labels; "
                 "the stage starts again")
        ck = {}
    state = {"pass": int(ck.get("pass", 0)), "next_frame": int(ck.get("next_frame", 0)),
             "n_saturated": int(ck.get("n_saturated", 0)), "n_no_reference": int(ck.get("n_no_reference", 0)),
             "n_frames": int(ck.get("n_frames", 0)), "done_in_pass": int(ck.get("done_in_pass", 0))}
    hist = RhoDHistogram(ck["counts"], ck["seen"]) if "counts" in ck else RhoDHistogram.empty(n_pts)
    sums = (RhoSSums(**{name: ck[name] for name in RhoSSums.__dataclass_fields__}) if "sy" in ck
            else RhoSSums.empty(len(alpha), n_pts))
    rho_d = ck.get("rho_d", np.zeros((n_pts, 3), np.float32))
    seen = ck.get("seen_mask", np.zeros(n_pts, bool)).astype(bool)
    rho_s = ck.get("rho_s", np.zeros((len(alpha), 3), np.float32))
    # pass 1's registered samples per cluster: the rates of the rho_s draws (even_rates)
    cluster_counts = ck.get("cluster_counts", np.zeros(len(alpha), np.int64)).astype(np.int64)
    labels = np.asarray(ck.get("labels_now", labels_ir), np.int32)
    lab_sums = (LabelSums(**{name: ck["lab_" + name] for name in LabelSums.__dataclass_fields__})
                if "lab_w" in ck else None)       # made when the labels pass starts

    def save():
        # Copies: the running arrays keep changing in place after the checkpoint is taken.
        arrays = {"counts": hist.counts, "seen": hist.seen, **sums.arrays, "rho_d": rho_d, "seen_mask": seen,
                  "rho_s": rho_s, "cluster_counts": cluster_counts, "labels_now": labels,
                  **({"lab_" + k: v for k, v in lab_sums.arrays.items()} if lab_sums is not None else {})}
        ctx.save_checkpoint({**state, **{k: np.array(v) for k, v in arrays.items()}})

    pending: list[RhoSDraw] = []    # the last pass-2 frame's draw, its S still computing

    def add_pending():
        robust = robust_k > 0 and state["pass"] > 1
        while pending:
            add_rho_s(sums, pending.pop(), labels, D, rho_d, rho_s if robust else None, robust_k)

    next_preview_t = 0.0
    while state["pass"] < len(passes):
        kind = passes[state["pass"]]
        with_spec = kind == "rho_d" and state["pass"] > 0
        rates = even_rates(cluster_counts / max(state["n_frames"], 1), DRAW_FILL * budget)
        if state["done_in_pass"] == 0 and state["pass"] > 0:
            if kind == "rho_d":
                hist = RhoDHistogram.empty(n_pts)
            elif kind == "labels":
                lab_sums = LabelSums.empty(len(alpha), n_pts)
            else:
                sums = RhoSSums.empty(len(alpha), n_pts)
        for depth_fr, rgb_fr in paired_with_depth(ctx.source.frames(STAGE, ("depth", "rgb"), state["next_frame"]),
                                                  "rgb"):
            got = frames.samples(depth_fr, rgb_fr)
            if got is not None:
                idx, L, eye, counts = got
                if state["pass"] == 0:
                    state["n_saturated"] += counts["saturated"]
                    state["n_no_reference"] += counts["no_reference"]
                    state["n_frames"] += 1
                    cluster_counts += np.bincount(labels[idx], minlength=len(alpha))
                if kind == "labels":
                    add_label_samples(lab_sums, frames, integ, idx, L, eye, int(rgb_fr.i), seen, D, rho_d,
                                      len(alpha), label_cap, budget)
                elif kind == "rho_d":
                    y = L
                    if with_spec:
                        S = _waited(_specular(integ, frames.N[idx], frames.view_dirs(idx, eye), labels[idx],
                                              budget), len(idx))
                        y = L - rho_s[labels[idx]] * S
                    hist.add(idx, np.maximum(y, 0.0) / np.maximum(D[idx], 1e-8))
                else:
                    # One frame behind: this frame's S computes while the next one registers.
                    add_pending()
                    pending.append(rho_s_draw(frames, integ, idx, L, eye, int(rgb_fr.i), seen, labels, D, rho_d,
                                              rates, budget))
            state["next_frame"] = int(rgb_fr.i) + 1
            state["done_in_pass"] += 1
            frac = (state["pass"] + state["done_in_pass"] / max(n_total, 1)) / len(passes)
            preview = {}
            if state["done_in_pass"] % 10 == 0 and time.monotonic() >= next_preview_t:
                add_pending()
                t_preview = time.monotonic()
                if kind == "rho_d":
                    r, _ = hist.trimmed_mean(trim) if with_spec else hist.percentile(q)
                    preview = {"rho_d": r, "colour": np.clip(r * D, 0, None).astype(np.float32)}
                elif kind == "rho_s":
                    rs = sums.solve(estimator, labels)[0]
                    preview = {"rho_d": rho_d, "rho_s": rs,
                               "colour": (rho_d * D + rs[labels] * D).astype(np.float32)}
                next_preview_t = t_preview + (time.monotonic() - t_preview) / PREVIEW_SHARE
            if state["done_in_pass"] % every == 0:
                add_pending()
                save()
            yield Progress(STAGE, min(frac, 1.0), f"{kind} pass {state['pass'] + 1}/{len(passes)}: "
                           f"frame {state['done_in_pass']}/{n_total}", preview)
        add_pending()
        if kind == "rho_d":
            rho_d, seen = hist.trimmed_mean(trim) if with_spec else hist.percentile(q)
        elif kind == "labels":
            labels = relabel(labels_ir, lab_sums.costs(rho_s), lab_sums.w, rgb_margin)
        else:
            rho_s = sums.solve(estimator, labels)[0]
        state["pass"] += 1
        state["next_frame"] = 0
        state["done_in_pass"] = 0
        save()

    rho_s, rms, clamped, within = sums.solve(estimator, labels)
    if state["n_frames"] == 0:
        ctx.warn("albedo: no RGB frame had a tracked pose; rho_d and rho_s are empty")
    unseen = int((~seen).sum())
    if unseen:
        ctx.warn(f"albedo: {unseen} of {n_pts} points were never seen in RGB; finalize fills them")
    if state["n_no_reference"]:
        ctx.warn(f"albedo: {state['n_no_reference']} samples dropped: their frame showed no white marker")
    if clamped.any():
        ctx.warn(f"albedo: rho_s clamped to [0, 1] in {int(clamped.sum())} cluster channel(s)")
    few = np.flatnonzero(~within) if estimator == "within" else []
    if len(few):
        ctx.warn(f"albedo: cluster(s) {few.tolist()} had fewer than {MIN_WITHIN_POINTS} points seen twice in "
                 "pass 2: their rho_s is eq. 8's, with rho_d fixed")
    sigma = standard_error(sums, rho_s, within, labels)
    sigma = np.where(np.isfinite(sigma), sigma, np.float32(RHO_S_MAX)).astype(np.float32)
    for msg in uncertain_messages(rho_s, sigma):
        ctx.warn(msg)
    moved = int((labels != labels_ir).sum()) if rgb_margin > 0 else 0
    return AlbedoResult(rho_d.astype(np.float32), np.where(seen, hist.seen, 0).astype(np.int32), rho_s,
                        sums.count.copy(), rms, clamped, integ.name, state["n_saturated"],
                        state["n_no_reference"], state["n_frames"], within,
                        labels.copy() if rgb_margin > 0 else np.zeros(0, np.int32), moved, sigma)


def uncertain_clusters(rho_s: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(K,) bool: the clusters whose rho_s (K, 3) has a standard error sigma (K, 3) above
    RHO_S_UNCERTAIN of its value (of RHO_S_NOTICEABLE when lower: a lobe that faint is
    measured as absent, not as uncertain)."""
    rho_s, sigma = np.asarray(rho_s), np.asarray(sigma)
    return sigma.max(1) > RHO_S_UNCERTAIN * np.maximum(rho_s.max(1), RHO_S_NOTICEABLE)


def uncertain_messages(rho_s: np.ndarray, sigma: np.ndarray) -> list[str]:
    """A warning for each cluster of :func:`uncertain_clusters`."""
    return [f"albedo: cluster {j}: rho_s {' / '.join(f'{x:.3f}' for x in rho_s[j])} is uncertain "
            f"(one standard error {100 * sigma[j].max() / max(float(rho_s[j].max()), 1e-6):.0f} %): its radiance "
            "hardly changed between the views that saw it, so no highlight was caught; scan it from where a light "
            "reflects in it" for j in np.flatnonzero(uncertain_clusters(rho_s, sigma))]


def add_label_samples(lab_sums: LabelSums, frames: _Frames, integ, idx: np.ndarray, L: np.ndarray,
                      eye: np.ndarray, seed: int, seen: np.ndarray, D: np.ndarray, rho_d: np.ndarray,
                      k: int, cap: int, block: int) -> None:
    """A labels-pass frame: of its registered samples (idx (M,), L (M, 3), camera centre eye
    (3,)), those of points with a rho_d (seen (N,)), at most ``cap`` drawn with the frame
    index as seed, go into ``lab_sums`` with y = L - D rho_d and S for each of the k
    clusters (in blocks of ``block`` rows)."""
    keep = np.flatnonzero(seen[idx])
    if len(keep) > cap:
        keep = np.sort(np.random.default_rng(seed).choice(keep, cap, replace=False))
    i = idx[keep]
    if not len(i):
        return
    n, wo = frames.N[i], frames.view_dirs(i, eye)
    S = np.stack([_waited(_specular(integ, n, wo, np.full(len(i), c, np.int32), block), len(i)) for c in range(k)])
    lab_sums.add(i, L[keep] - D[i] * rho_d[i], S)


@dataclass
class RhoSDraw:
    """A pass-2 frame's drawn samples: points i (B,), L - D rho_d (B, 3), and their S still
    computing (:func:`_specular`'s blocks)."""

    i: np.ndarray
    y: np.ndarray
    S_blocks: list


def rho_s_draw(frames: _Frames, integ, idx: np.ndarray, L: np.ndarray, eye: np.ndarray, seed: int,
               seen: np.ndarray, labels: np.ndarray, D: np.ndarray, rho_d: np.ndarray, rates: np.ndarray,
               budget: int) -> RhoSDraw:
    """One pass-2 frame's samples for the rho_s sums: of the frame's registered samples
    (idx (M,), L (M, 3), camera centre eye (3,)), those of points with a rho_d (seen (N,)
    bool), each drawn with its cluster's rate (rates (K,), :func:`even_rates`) by priorities
    seeded by ``seed`` (the frame index, so a resumed pass draws the same); at most ``budget``
    of them (:func:`per_cluster_draw`), so that S is one block of ``budget`` rows.
    labels (N,), D and rho_d (N, 3) are per point. S is dispatched, not waited for:
    :func:`add_rho_s` waits.
    """
    keep = np.flatnonzero(seen[idx])
    prio = np.random.default_rng(seed).random(len(keep))
    lab = labels[idx[keep]]
    drawn = np.flatnonzero(prio < rates[lab])
    if len(drawn) > budget:
        drawn = drawn[per_cluster_draw(lab[drawn], budget, prio[drawn])]
    keep = keep[drawn]
    i = idx[keep]
    return RhoSDraw(i, L[keep] - D[i] * rho_d[i],
                    _specular(integ, frames.N[i], frames.view_dirs(i, eye), labels[i], budget))


def add_rho_s(sums: RhoSSums, draw: RhoSDraw, labels: np.ndarray, D: np.ndarray, rho_d: np.ndarray,
              rho_s_before: np.ndarray | None, robust_k: float) -> None:
    """Add a frame's draw to the rho_s sums once its S is back. With ``rho_s_before`` (K, 3),
    the pass before's rho_s, each sample is weighted by Tukey's biweight (``robust_k``) of its
    residual against that model: it says which samples the model cannot explain."""
    i, y = draw.i, draw.y
    S = _waited(draw.S_blocks, len(i))
    w = None
    if rho_s_before is not None:
        prev = rho_s_before[labels[i]] * S
        w = biweight(y - prev, D[i] * rho_d[i] + prev, robust_k)
    sums.add(labels[i], i, S, y, w)


def fill_level(sizes: np.ndarray, budget: float) -> float:
    """The level r >= 0 at which sum(min(sizes, r)) reaches ``budget`` for sizes (K,) >= 0 (the
    largest size when all of them fit): filling the clusters as evenly as their sizes allow."""
    s = np.sort(np.asarray(sizes, np.float64))
    k = len(s)
    if k == 0 or s.sum() <= budget:
        return float(s[-1]) if k else 0.0
    below = np.concatenate([[0.0], np.cumsum(s)[:-1]])         # the sizes under each s_j
    j = int(np.searchsorted(below + s * (k - np.arange(k)), budget, side="right"))
    return float((budget - below[j]) / (k - j))


def even_rates(mean_counts: np.ndarray, budget: int) -> np.ndarray:
    """Per cluster (K,), the share of its samples to draw in every frame so that a frame of
    average make-up (mean_counts (K,) samples per frame) draws ``budget`` in all, the clusters
    as evenly filled as their sizes allow (rate 1 for a cluster smaller than its share)."""
    m = np.asarray(mean_counts, np.float64)
    r = fill_level(m, budget)
    return np.where(m > 0, np.minimum(m, r) / np.where(m > 0, m, 1.0), 0.0)


def per_cluster_draw(labels: np.ndarray, budget: int, priority: np.ndarray) -> np.ndarray:
    """Indices of at most ``budget`` of the M samples with cluster labels (M,) int >= 0: in
    each cluster the samples of lowest ``priority`` (M,) float, the clusters as evenly
    filled as their sizes allow. Random priorities give a uniform random subset of each
    cluster.

    The order is by rank within the cluster, then priority: the first ``budget`` of that
    order are the draw. Each cluster takes min(size, r) for the largest level r that fits,
    and the budget left over goes to the clusters whose next sample (rank r) has the lowest
    priority. Only selections are sorted (argpartition per cluster), not all M samples:
    3 full sorts of M = 30,000 cost 5 ms a frame.

    An even share keeps a small cluster (a hoof, a handle) from getting a handful of samples
    per frame when the draw is uniform over the whole frame. As a frame's whole draw it
    reweights the frames (a cluster's share is the same whether the frame shows little or
    much of it), which biased the within-point rho_s; the stage now draws at a rate per
    cluster and uses this only to cut a busy frame back to its budget.
    """
    labels = np.asarray(labels)
    priority = np.asarray(priority)
    budget = max(int(budget), 0)
    sizes = np.bincount(labels) if len(labels) else np.zeros(0, np.int64)
    # The largest whole level r with sum(min(size, r)) <= budget (guarded against rounding).
    lo = int(np.floor(fill_level(sizes, budget)))
    while lo > 0 and np.minimum(sizes, lo).sum() > budget:
        lo -= 1
    while lo < sizes.max(initial=0) and np.minimum(sizes, lo + 1).sum() <= budget:
        lo += 1
    take = np.minimum(sizes, lo)
    left = budget - int(take.sum())
    members, ranked = [], []
    for k in np.flatnonzero(sizes):
        mem = np.flatnonzero(labels == k)
        q = min(int(take[k]) + 1, len(mem))             # rank r too, in case it is topped up
        first = mem[np.argpartition(priority[mem], q - 1)[:q]] if q < len(mem) else mem
        members.append(first[np.argsort(priority[first], kind="stable")])
    # Clusters that hold a sample of rank r compete for what is left, lowest priority first.
    extra = [k for k, m in enumerate(members) if len(m) > take[labels[m[0]]]]
    nxt = np.array([priority[members[k][-1]] for k in extra])
    winners = {extra[j] for j in np.argsort(nxt, kind="stable")[:left]}
    for k, m in enumerate(members):
        ranked.append(m[:int(take[labels[m[0]]]) + (k in winners)])
    if not ranked:
        return np.zeros(0, np.int64)
    pick = np.concatenate(ranked)
    rank = np.concatenate([np.arange(len(m)) for m in ranked])
    return pick[np.lexsort((priority[pick], rank))]


def _specular(integ, n: np.ndarray, wo: np.ndarray, cluster: np.ndarray, cap: int) -> list:
    """S for M samples (M, 3) each, in fixed-size blocks of ``cap`` (one compiled shape),
    dispatched and not waited for: -> the blocks' results, (cap, 3) jax arrays, for
    :func:`_waited`. The padding rows face away from their view (S = 0), which the fast
    integrator does not compute."""
    blocks = []
    for a in range(0, len(n), cap):
        b = min(a + cap, len(n))
        pad = cap - (b - a)
        nn = np.pad(n[a:b], ((0, pad), (0, 0)), constant_values=0.0)
        nn[b - a:, 2] = 1.0
        ww = np.pad(wo[a:b], ((0, pad), (0, 0)), constant_values=0.0)
        ww[b - a:, 2] = -1.0
        blocks.append(integ.specular(nn, ww, np.pad(cluster[a:b], (0, pad))))
    return blocks


def _waited(blocks: list, m: int) -> np.ndarray:
    """The M rows (M, 3) float32 of :func:`_specular`'s blocks, once computed."""
    if not blocks:
        return np.zeros((0, 3), np.float32)
    return np.concatenate([np.asarray(b, np.float32) for b in blocks])[:m]
