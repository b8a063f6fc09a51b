"""Open a FrameSource by kind: the virtual Kinect, a recording on disk, or the live device."""
from __future__ import annotations

from pathlib import Path

from .frames import FrameSource

SOURCE_KINDS = ("virtual", "recording", "device")


def open_source(kind: str, path: str | Path | None = None, preset: str = "three-materials",
                seed: int = 0, frames: int | None = None, device_index: int = 0) -> FrameSource:
    """Return a FrameSource.

    kind: "virtual" (preset, seed, frames), "recording" (path to a .afrec folder) or
    "device" (device_index; every frame is recorded into ``path`` before the stages see
    it). Heavy modules are imported only for the kind asked for.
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
        if path is None:
            raise ValueError("source 'device' needs a path where the live recording is written")
        from .kinect.device import KinectDevice
        from .kinect.live import LiveSource

        return LiveSource(KinectDevice.open(device_index), Path(path))
    raise ValueError(f"source kind {kind!r} is not one of {', '.join(SOURCE_KINDS)}")


# Which streams the live device must send while each stage runs (paper §8: RGB and IR
# never stream together; depth and IR do).
LIVE_STREAMS = {"environment": ("depth", "rgb"), "geometry": ("depth", "ir"),
                "reflectance": ("depth", "ir"), "albedo": ("depth", "rgb")}


def start_live_phase(source, stage: str) -> None:
    """Point a live source at ``stage``'s phase and start the streams that phase needs."""
    if not hasattr(source, "switch_video") or stage not in LIVE_STREAMS:
        return
    source.phase = stage
    streams = LIVE_STREAMS[stage]
    if getattr(source.device, "streams", None):
        source.switch_video(streams[1])
    else:
        source.start(streams)


def source_for_input(spec: str, record_to: str | Path | None = None) -> FrameSource:
    """Interpret a CLI ``--input``: ``virtual[:PRESET]``, ``device[:INDEX]`` or a recording path.

    A device records into ``record_to`` (a .afrec folder) as it streams.
    """
    head, _, tail = spec.partition(":")
    if head == "virtual":
        return open_source("virtual", preset=tail or "three-materials")
    if head == "device":
        if tail and not tail.isdigit():
            raise ValueError(f"--input {spec!r}: device index must be a number")
        return open_source("device", path=record_to, device_index=int(tail or 0))
    p = Path(spec)
    if not p.exists():
        raise FileNotFoundError(f"--input {spec!r}: no such recording folder "
                                "(or use virtual[:PRESET] / device[:INDEX])")
    return open_source("recording", path=p)
