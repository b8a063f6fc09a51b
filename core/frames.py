"""Frames and frame sources: what every stage consumes.

A ``FrameSource`` is the one interface over the virtual Kinect, recordings on disk and
the live device. It exposes the recording metadata (the ``recording.json`` dict of the
AppFusion recording format v1) and yields ``Frame`` objects in arrival order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

STREAMS = ("depth", "ir", "rgb")


@dataclass
class Frame:
    """One image from one stream.

    data: depth (H, W) uint16 raw (encoding per ``meta["depth"]["encoding"]``);
          ir (H, W) uint16 0..1023; rgb (H, W) uint8 Bayer GRBG or (H, W, 3) uint8 RGB.
    """

    i: int
    t: float
    phase: str
    stream: str
    data: np.ndarray
    extra: dict = field(default_factory=dict)


@runtime_checkable
class FrameSource(Protocol):
    """Anything that yields frames of a scan."""

    meta: dict

    def frames(self, phase: str | None = None, streams: tuple[str, ...] | None = None,
               start: int = 0) -> Iterator[Frame]:
        """Frames in order, optionally only one phase and some streams, from index ``start`` on."""
        ...


def paired_with_depth(frames: Iterator[Frame], image: str = "ir") -> Iterator[tuple[Frame, Frame]]:
    """Pair each depth frame with the ``image`` frame ("ir" or "rgb") that shares its
    timestamp (they are taken together), as (depth, image).

    Unpaired frames are skipped: the stages that read pairs need both.
    """
    pending: dict[str, Frame] = {}
    for fr in frames:
        if fr.stream not in ("depth", image):
            continue
        other = image if fr.stream == "depth" else "depth"
        mate = pending.get(other)
        if mate is not None and abs(mate.t - fr.t) < 1e-6:
            pending.clear()
            yield (mate, fr) if other == "depth" else (fr, mate)
        else:
            pending = {fr.stream: fr}
