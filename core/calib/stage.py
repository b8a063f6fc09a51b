"""The calibrate stage (paper §6): IR background noise and response from a white-sheet recording.

Reads phase "calibrate": IR frames flagged ``extra["emitter"] == "off"`` give the
background (:mod:`.ir_noise`); emitter-on IR frames paired with depth frames of the
sheet at several distances give gamma, the shifted-Gamma (k, theta) and the gain c
(:mod:`.ir_response`), then, in a second pass at every pixel, the emitter's gain per
direction (:mod:`.emitter_gain`).

A scan's own recording seldom holds the sheet: the option ``calibrate.recording`` names a
white-sheet recording of the same Kinect, read when the scan's recording has no calibrate
phase. Options: ``recording`` (a path), ``emitter_gain`` (default True: measure the map).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Generator

import numpy as np

from ..frames import paired_with_depth
from ..session import Progress, StageContext
from .depth import depth_to_metres, intrinsics
from .emitter_gain import EmitterGain, EmitterGrid, GainAccumulator
from .ir_noise import background_level
from .ir_response import calibrate_response, sheet_s, sheet_view

STAGE = "calibrate"
PHASE = "calibrate"
SATURATED = 1023


@dataclass
class IrCalibrationResult:
    """gamma: response exponent; k, theta: the emitter gain's shifted Gamma; gain_c: counts per
    unit x^gamma; background: emitter-off level (counts); noise_sigma: its per-pixel temporal
    sigma; distances_m (F,): median sheet depth of each emitter-on view used; emitter_gain,
    emitter_gain_samples (H, W) and emitter_gain_f_px the emitter's gain map
    (:class:`.emitter_gain.EmitterGain`; (0, 0) when not measured); recording the
    white-sheet recording read ("" for the scan's own) and its device serial."""

    gamma: float
    k: float
    theta: float
    gain_c: float
    background: float
    noise_sigma: float
    n_dark_frames: int
    distances_m: np.ndarray
    emitter_gain: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    emitter_gain_samples: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int32))
    emitter_gain_f_px: float = 0.0
    recording: str = ""
    serial: str = ""

    def gain_map(self) -> EmitterGain | None:
        if np.asarray(self.emitter_gain).size == 0:
            return None
        return EmitterGain(np.asarray(self.emitter_gain, np.float32), np.asarray(self.emitter_gain_samples, np.int32),
                           float(self.emitter_gain_f_px))


def _serial(meta: dict) -> str:
    return str(meta.get("device", {}).get("serial", "") or "")


def _has_sheet(meta: dict) -> bool:
    return PHASE in [p.get("name") for p in meta.get("phases", [])]


def _sheet_source(ctx: StageContext):
    """(the source holding the calibrate phase or None, its path or ""): the scan's own, else
    the recording named by option calibrate.recording, checked to be of the same device."""
    if _has_sheet(ctx.source.meta):
        return ctx.source, ""
    path = ctx.settings.option(STAGE, "recording", None)
    if not path:
        return None, ""
    from ..recording.reader import RecordingSource

    if not Path(path).is_dir():
        raise ValueError(f"option calibrate.recording={path!r}: no such recording folder")
    src = RecordingSource(path)
    if not _has_sheet(src.meta):
        raise ValueError(f"option calibrate.recording={path!r}: the recording has no calibrate phase "
                         "(record the white sheet with the preset or phase 'calibrate')")
    mine, theirs = _serial(ctx.source.meta), _serial(src.meta)
    if mine and theirs and mine != theirs:
        raise ValueError(f"option calibrate.recording={path!r}: recorded with Kinect {theirs}, this scan with "
                         f"{mine}; each emitter has its own pattern, so calibrate with the scan's own Kinect")
    return src, str(path)


def run_calibrate(ctx: StageContext) -> Generator[Progress, None, IrCalibrationResult | None]:
    measure = ctx.settings.flag(STAGE, "emitter_gain", True)   # checked before the sheet is read
    source, path = _sheet_source(ctx)
    if source is None:
        msg = ("the recording has no calibrate phase (a white sheet and emitter-off frames) and option "
               "calibrate.recording names none: using default IR calibration")
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    meta = source.meta
    K_ir, K_d = intrinsics(meta["ir"]), intrinsics(meta["depth"])
    emitter = np.asarray(meta.get("emitter", {}).get("position_in_depth_m", [0.075, 0.0, 0.0]), np.float64)

    dark = [np.asarray(fr.data) for fr in source.frames(PHASE, ("ir",)) if fr.extra.get("emitter") == "off"]
    if not dark:
        msg = "calibrate: no emitter-off IR frames (extra emitter = 'off'): the background cannot be measured"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    bg, sigma = background_level(np.stack(dark))
    yield Progress(STAGE, 0.1, f"IR background {bg:.2f} counts (sigma {sigma:.2f}) from {len(dark)} dark frames")

    def lit_pairs():
        for depth_fr, ir_fr in paired_with_depth(source.frames(PHASE, ("depth", "ir"))):
            if ir_fr.extra.get("emitter", "on") != "off":
                yield np.asarray(ir_fr.data), depth_to_metres(depth_fr.data, meta["depth"]), str(ir_fr.i)

    views = []
    for ir, depth_m, frame in lit_pairs():
        views.append(sheet_view(ir, depth_m, K_ir, K_d, emitter, frame=frame))
        yield Progress(STAGE, 0.1 + 0.4 * min(1.0, len(views) / 60),
                       f"sheet view {len(views)} at {views[-1].distance_m:.2f} m")
    if not views:
        msg = "calibrate: no emitter-on depth+IR pairs of the sheet: the response cannot be measured"
        ctx.warn(msg)
        yield Progress(STAGE, 1.0, msg, warnings=[msg])
        return None
    resp = calibrate_response(views, bg)
    msg = (f"IR response gamma {resp.gamma:.3f}, emitter gain Gamma(k {resp.k:.2f}, theta {resp.theta:.2f}), "
           f"background {bg:.2f} counts")
    yield Progress(STAGE, 0.5, msg)
    result = IrCalibrationResult(resp.gamma, resp.k, resp.theta, resp.gain_c, bg, sigma, len(dark),
                                 np.array([v.distance_m for v in views]), recording=path, serial=_serial(meta))
    if measure:
        gain = yield from _measure_gain(lit_pairs(), len(views), resp.gamma, bg, K_ir, K_d, emitter, meta["ir"])
        result.emitter_gain, result.emitter_gain_samples = gain.gain, gain.n_samples
        result.emitter_gain_f_px = gain.f_px
        msg += f"; emitter gain map over {gain.measured_share:.0%} of its {gain.gain.size} cells"
    yield Progress(STAGE, 1.0, msg)
    return result


def _measure_gain(pairs, n_views: int, gamma: float, bg: float, K_ir: np.ndarray, K_d: np.ndarray,
                  emitter: np.ndarray, ir_meta: dict) -> Generator[Progress, None, EmitterGain]:
    """The emitter's gain map from the sheet views (ir, depth_m, frame) at every pixel;
    saturated pixels are left out, as their s is clipped."""
    grid = EmitterGrid.for_camera(K_ir, (int(ir_meta["height"]), int(ir_meta["width"])), float(emitter[0]))
    acc = GainAccumulator(grid)
    for j, (ir, depth_m, frame) in enumerate(pairs):
        v = sheet_view(ir, depth_m, K_ir, K_d, emitter, frame=frame, step=1, grid=grid)
        s = np.where(v.counts >= SATURATED, np.nan, sheet_s(v, bg, gamma))
        acc.add(v.cells, s)
        yield Progress(STAGE, 0.5 + 0.5 * min(0.99, (j + 1) / max(1, n_views)),
                       f"emitter gain: sheet view {j + 1} of {n_views}")
    return acc.finish()
