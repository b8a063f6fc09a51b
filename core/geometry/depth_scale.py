"""Depth frames to metres, with a check that the encoding and scale make sense.

A folder of millimetre PNGs (7-Scenes, TUM) declared as 11-bit disparity, or disparity
declared as millimetres, converts without error into nonsense depth that tracking then
fails on for obscure reasons. The raw values tell the cases apart, so the first frames
are checked and the mistake is named.
"""
from __future__ import annotations

import numpy as np

from ..calib.depth import depth_to_metres
from ..kinect.decode import DEPTH_NO_VALUE

PLAUSIBLE_M = (0.25, 6.0)     # a Kinect v1 reads about 0.4-4 m


def depth_metres_checked(raw: np.ndarray, depth_meta: dict, where: str) -> np.ndarray:
    """``depth_to_metres`` plus a sanity check; raises ValueError naming ``where`` and the likely cause."""
    raw = np.asarray(raw)
    enc = depth_meta.get("encoding")
    if enc == "kinect-disparity-11" and raw.size and int(raw.max()) > DEPTH_NO_VALUE:
        raise ValueError(f"{where}: raw depth reaches {int(raw.max())}, beyond 11-bit disparity (max 2047); "
                         "these look like millimetres (a 7-Scenes/TUM-style depth PNG?): set "
                         "depth.encoding to 'depth-mm'")
    if enc == "depth-mm" and raw.size and np.mean(raw == DEPTH_NO_VALUE) > 0.02 and int(raw.max()) <= DEPTH_NO_VALUE:
        raise ValueError(f"{where}: {np.mean(raw == DEPTH_NO_VALUE):.0%} of the pixels read exactly 2047, the "
                         "Kinect's 11-bit disparity no-value, and none exceed it: this looks like raw disparity "
                         "declared as depth.encoding 'depth-mm'")
    d = depth_to_metres(raw, depth_meta)
    valid = d > 0
    if valid.mean() < 0.05:
        raise ValueError(f"{where}: only {valid.mean():.1%} of the pixels have a depth reading after decoding "
                         f"as {enc!r}; wrong depth.encoding or disparity_to_depth?")
    med = float(np.median(d[valid]))
    if not PLAUSIBLE_M[0] <= med <= PLAUSIBLE_M[1]:
        raise ValueError(f"{where}: median depth {med:.3f} m is outside the Kinect's range "
                         f"{PLAUSIBLE_M[0]}-{PLAUSIBLE_M[1]} m: wrong depth scale or encoding {enc!r}")
    return d
