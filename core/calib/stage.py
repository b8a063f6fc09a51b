"""The calibrate stage (paper §6): IR background noise and response from a white-sheet recording.

Reads phase "calibrate": IR frames flagged ``extra["emitter"] == "off"`` give the
background (:mod:`.ir_noise`); emitter-on IR frames paired with depth frames of the
sheet at several distances give gamma, the shifted-Gamma (k, theta) and the gain c
(:mod:`.ir_response`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Generator

import numpy as np

from ..frames import paired_with_depth
from ..session import Progress, StageContext
from .depth import depth_to_metres, intrinsics
from .ir_noise import background_level
from .ir_response import calibrate_response, sheet_view

STAGE = "calibrate"
PHASE = "calibrate"


@dataclass
class IrCalibrationResult:
    """gamma: response exponent; k, theta: the emitter gain's shifted Gamma; gain_c: counts per
    unit x^gamma; background: emitter-off level (counts); noise_sigma: its per-pixel temporal
    sigma; distances_m (F,): median sheet depth of each emitter-on view used."""

    gamma: float
    k: float
    theta: float
    gain_c: float
    background: float
    noise_sigma: float
    n_dark_frames: int
    distances_m: np.ndarray


def run_calibrate(ctx: StageContext) -> Generator[Progress, None, IrCalibrationResult | None]:
    meta = ctx.source.meta
    if PHASE not in [p.get("name") for p in meta.get("phases", [])]:
        msg = "the recording has no calibrate phase (a white sheet and emitter-off frames): using default IR calibration"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    K_ir, K_d = intrinsics(meta["ir"]), intrinsics(meta["depth"])
    emitter = np.asarray(meta.get("emitter", {}).get("position_in_depth_m", [0.075, 0.0, 0.0]), np.float64)

    dark = [np.asarray(fr.data) for fr in ctx.source.frames(PHASE, ("ir",)) if fr.extra.get("emitter") == "off"]
    if not dark:
        msg = "calibrate: no emitter-off IR frames (extra emitter = 'off'): the background cannot be measured"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    bg, sigma = background_level(np.stack(dark))
    yield Progress(STAGE, 0.1, f"IR background {bg:.2f} counts (sigma {sigma:.2f}) from {len(dark)} dark frames")

    views = []
    for depth_fr, ir_fr in paired_with_depth(ctx.source.frames(PHASE, ("depth", "ir"))):
        if ir_fr.extra.get("emitter", "on") == "off":
            continue
        depth_m = depth_to_metres(depth_fr.data, meta["depth"])
        views.append(sheet_view(np.asarray(ir_fr.data), depth_m, K_ir, K_d, emitter, frame=str(ir_fr.i)))
        yield Progress(STAGE, 0.1 + 0.6 * min(1.0, len(views) / 60),
                       f"sheet view {len(views)} at {views[-1].distance_m:.2f} m")
    if not views:
        msg = "calibrate: no emitter-on depth+IR pairs of the sheet: the response cannot be measured"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    resp = calibrate_response(views, bg)
    msg = (f"IR response gamma {resp.gamma:.3f}, emitter gain Gamma(k {resp.k:.2f}, theta {resp.theta:.2f}), "
           f"background {bg:.2f} counts")
    yield Progress(STAGE, 1.0, msg)
    return IrCalibrationResult(resp.gamma, resp.k, resp.theta, resp.gain_c, bg, sigma, len(dark),
                               np.array([v.distance_m for v in views]))
