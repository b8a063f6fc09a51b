"""IR background level (paper §6): the mode of the histogram of emitter-off frames."""
from __future__ import annotations

import numpy as np


def histogram_mode(values: np.ndarray, bin_width: float = 1.0) -> float:
    """Centre of the most populated bin of finite values (any shape), bins of ``bin_width``."""
    v = np.asarray(values, np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("histogram_mode: no finite values")
    lo = np.floor(v.min() / bin_width) * bin_width
    counts = np.bincount(((v - lo) / bin_width).astype(np.int64))
    return float(lo + (np.argmax(counts) + 0.5) * bin_width)


def background_level(frames: np.ndarray, bin_width: float = 0.25) -> tuple[float, float]:
    """Emitter-off IR frames (F, H, W) -> (background level, per-pixel temporal noise sigma), counts.

    As the paper: average the frames, and take the histogram bin with most pixels. Bins
    are a quarter count wide since the average of integer counts is finer than a count.
    """
    f = np.asarray(frames, np.float64)
    if f.ndim != 3 or f.shape[0] < 1:
        raise ValueError(f"background_level: frames must be (F, H, W) with F >= 1, got {f.shape}")
    level = histogram_mode(f.mean(0), bin_width)
    sigma = float(np.median(f.std(0, ddof=1))) if f.shape[0] > 1 else float("nan")
    return level, sigma


def background_from_unlit(ir: np.ndarray, depth_m: np.ndarray, K_ir: np.ndarray, K_depth: np.ndarray,
                          min_pixels: int = 2000) -> tuple[float, str]:
    """Estimate the background without a calibration: the mode of IR pixels (H, W) with no depth.

    Pixels the depth camera reads nothing at are unlit or empty, so they hold the
    background. Returns (level, how it was found) for the user's message.
    """
    h, w = ir.shape
    rows, cols = np.mgrid[0:h, 0:w]
    # Same camera, different grids: map IR pixels to depth pixels through the two Ks.
    cd = np.rint((cols - K_ir[0, 2]) * K_depth[0, 0] / K_ir[0, 0] + K_depth[0, 2]).astype(np.int64)
    rd = np.rint((rows - K_ir[1, 2]) * K_depth[1, 1] / K_ir[1, 1] + K_depth[1, 2]).astype(np.int64)
    hd, wd = depth_m.shape
    inside = (cd >= 0) & (cd < wd) & (rd >= 0) & (rd < hd)
    unlit = np.zeros_like(inside)
    unlit[inside] = depth_m[rd[inside], cd[inside]] <= 0
    if int(unlit.sum()) >= min_pixels:
        return histogram_mode(ir[unlit]), f"(mode of {int(unlit.sum())} pixels without depth)"
    low = np.sort(ir.ravel())[: max(1, ir.size // 20)]
    return histogram_mode(low), "(mode of the darkest 5% of pixels: few pixels without depth)"
