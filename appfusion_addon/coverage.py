"""Where the surface still lacks samples: views per sample point, counted off the main thread.

The stages may send ``"coverage"`` in their preview payload (docs/architecture.md); until
they do, the live view counts it itself (the reflectance stage does from its first frames;
the runner then sets ``stopped``). :class:`CoverageTracker` is a FeedSource observer:
in the reader thread it registers at most ``hz`` tracked depth frames per second to the
sample points (``project_visible`` on the depth camera, the same visibility the stages
use) and credits each seen point with the frames released since the last registration.
The IR camera is the depth camera, and the RGB camera sits 2.5 cm beside it, so the count
is the views the stage gets, up to that offset and the subsampling. Each registration also
leaves the coverage colours ready (``buffer``), so the main thread only copies them in.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from ..core.calib.depth import depth_to_metres, intrinsics
from ..core.frames import Frame
from ..core.geometry.registration import project_visible
from .colors import coverage_colors, rgba


class CoverageTracker:
    """Approximate views per point so far, read as a copy (``counts()``) or as what a
    registration left: ``buffer`` (N * 4,) float32 RGBA coverage colours (a new array each
    time, never written again) and ``total`` samples; ``version`` counts registrations."""

    def __init__(self, points_board: np.ndarray, normals_board: np.ndarray, frame_ids: np.ndarray,
                 T_board_depth: np.ndarray, meta: dict, hz: float = 8.0, min_cos: float = 0.15):
        self.P = np.asarray(points_board, np.float32)
        self.N = np.asarray(normals_board, np.float32)
        self.pose = {int(i): np.asarray(T, np.float64) for i, T in zip(frame_ids, T_board_depth)}
        self.meta = meta
        self.K = intrinsics(meta["depth"])
        self.shape = (int(meta["depth"]["height"]), int(meta["depth"]["width"]))
        self.period_s = 1.0 / hz
        self.min_cos = min_cos
        self._counts = np.zeros(len(self.P), np.int32)
        self._pending = 0
        self._last = -np.inf
        self._lock = threading.Lock()
        self.buffer: np.ndarray | None = None
        self.total = 0
        self.version = 0
        self.stopped = False      # the stage counts its own coverage: no more registrations

    def __call__(self, fr: Frame) -> None:
        if self.stopped or fr.stream != "depth":
            return
        T = self.pose.get(int(fr.i))
        if T is None:
            return            # untracked frames give the stages nothing either
        self._pending += 1
        now = time.monotonic()
        if now - self._last < self.period_s:
            return
        self._last = now
        idx, _ = project_visible(self.P, self.N, T, self.K, self.shape,
                                 depth_m=depth_to_metres(fr.data, self.meta["depth"]), min_cos=self.min_cos)
        with self._lock:
            self._counts[idx] += self._pending
            counts = self._counts.copy()
        self._pending = 0
        self.buffer, self.total = rgba(coverage_colors(counts)).ravel(), int(counts.sum())
        self.version += 1         # last: a reader that sees it finds the buffer above

    def counts(self) -> np.ndarray:
        with self._lock:
            return self._counts.copy()
