"""Image comparison for render checks (asset vs ground truth, Principled vs Ward)."""
from __future__ import annotations

import numpy as np


def psnr(rendered: np.ndarray, reference: np.ndarray, mask: np.ndarray, peak: float | None = None) -> float:
    """PSNR (dB) over ``mask (H, W)`` of two (H, W, C) linear images; peak = max of reference there."""
    m = np.asarray(mask, bool)
    if not m.any():
        raise ValueError("psnr: the mask selects no pixel")
    a, b = np.asarray(rendered, np.float64)[m], np.asarray(reference, np.float64)[m]
    peak = float(b.max()) if peak is None else float(peak)
    mse = float(((a - b) ** 2).mean())
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)
