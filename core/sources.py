"""Open a FrameSource by kind: the virtual Kinect, a recording on disk, or the live device."""
from __future__ import annotations

from pathlib import Path

from .frames import FrameSource

SOURCE_KINDS = ("virtual", "recording", "device")


def open_source(kind: str, path: str | Path | None = None, preset: str = "three-materials",
                seed: int = 0, frames: int | None = None, device_index: int = 0) -> FrameSource:
    """Return a FrameSource.

    kind: "virtual" (preset, seed, frames), "recording" (path to a .afrec folder) or
    "device" (device_index). Heavy modules are imported only for the kind asked for.
    """
    if kind == "virtual":
        from .simulate.session import VirtualKinect

        return VirtualKinect(preset, seed=seed, frames=frames)
    if kind == "recording":
        if path is None:
            raise ValueError("source 'recording' needs a path to a .afrec folder")
        from .recording.reader import RecordingSource

        return RecordingSource(Path(path))
    if kind == "device":
        from .kinect.device import open_device_source

        return open_device_source(device_index)
    raise ValueError(f"source kind {kind!r} is not one of {', '.join(SOURCE_KINDS)}")


def source_for_input(spec: str) -> FrameSource:
    """Interpret a CLI ``--input``: ``virtual[:PRESET]``, ``device[:INDEX]`` or a recording path."""
    head, _, tail = spec.partition(":")
    if head == "virtual":
        return open_source("virtual", preset=tail or "three-materials")
    if head == "device":
        if tail and not tail.isdigit():
            raise ValueError(f"--input {spec!r}: device index must be a number")
        return open_source("device", device_index=int(tail or 0))
    p = Path(spec)
    if not p.exists():
        raise FileNotFoundError(f"--input {spec!r}: no such recording folder "
                                "(or use virtual[:PRESET] / device[:INDEX])")
    return open_source("recording", path=p)
