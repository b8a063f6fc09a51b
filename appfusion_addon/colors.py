"""Point colours for the live preview, as plain arrays (no bpy): worked out off the main thread.

The stage worker turns each preview payload into the flat RGBA buffers that
``foreach_set`` takes, and the coverage tracker does the same for its counts in the
reader thread, so that a modal tick only copies finished buffers into Blender.
"""
from __future__ import annotations

import colorsys

import numpy as np

COVERAGE_TARGET = 5  # samples per point considered enough (the albedo figures use >= 5 views)
PREVIEW_ATTR, COVERAGE_ATTR, HIGHLIGHT_ATTR = "af_preview", "af_coverage", "af_highlight"


def cluster_palette(k: int) -> np.ndarray:
    """k distinct colours, (k, 3) float32 in 0..1."""
    return np.array([colorsys.hsv_to_rgb((i / max(k, 1) + 0.03) % 1.0, 0.75, 0.95) for i in range(k)],
                    np.float32).reshape(-1, 3)


def label_colors(labels: np.ndarray, k: int) -> np.ndarray:
    """(N,) cluster labels -> (N, 3) palette colours."""
    labels = np.asarray(labels, np.int64)
    return cluster_palette(k)[np.clip(labels, 0, max(k - 1, 0))]


def coverage_colors(counts: np.ndarray, target: int = COVERAGE_TARGET) -> np.ndarray:
    """(N,) sample counts -> (N, 3): red (none) through yellow to green (target or more)."""
    f = np.clip(np.asarray(counts, np.float32) / float(target), 0.0, 1.0)[:, None]
    red, green = np.array([0.9, 0.1, 0.1], np.float32), np.array([0.1, 0.85, 0.2], np.float32)
    return (1.0 - f) * red + f * green


def highlight_colors(seen: np.ndarray) -> np.ndarray:
    """(N,) bool, the points whose own highlight the IR saw -> (N, 3): green there, red where
    the cluster was voted from neighbours (coverage_colors' ends)."""
    return coverage_colors(np.asarray(seen, bool) * COVERAGE_TARGET)


def rgba(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) colours -> (N, 4) float32, clipped to 0..1, alpha 1."""
    out = np.ones((len(rgb), 4), np.float32)
    out[:, :3] = np.clip(rgb, 0.0, 1.0)
    return out


def payload_colors(preview: dict, n: int, k_hint: int = 0) -> np.ndarray | None:
    """The per-point colour (n, 3) a payload implies: rho_d (or a shaded colour) once known,
    else the cluster palette of its labels; None when it has neither for ``n`` points."""
    for key in ("rho_d", "colors", "colour"):
        c = preview.get(key)
        if c is not None and len(c) == n:
            return np.asarray(c, np.float32)
    labels = preview.get("labels")
    if labels is not None and len(labels) == n:
        labels = np.asarray(labels)
        k = max(k_hint, int(labels.max()) + 1 if labels.size else 0)
        return label_colors(labels, k)
    return None


def point_buffers(preview: dict, n: int, k_hint: int = 0) -> dict[str, np.ndarray]:
    """The flat (n * 4,) float32 RGBA buffers a payload implies, by colour attribute:
    ``af_preview`` (payload_colors), ``af_coverage`` (its "coverage" counts) and
    ``af_highlight`` (its "highlight", :func:`highlight_colors`)."""
    out = {}
    c = payload_colors(preview, n, k_hint)
    if c is not None:
        out[PREVIEW_ATTR] = rgba(c).ravel()
    cov = preview.get("coverage")
    if cov is not None and len(cov) == n:
        out[COVERAGE_ATTR] = rgba(coverage_colors(cov)).ravel()
    seen = preview.get("highlight")
    if seen is not None and len(seen) == n:
        out[HIGHLIGHT_ATTR] = rgba(highlight_colors(seen)).ravel()
    return out
