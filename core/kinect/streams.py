"""Start/stop sequences and camera controls (doc 2.4-2.6), as register writes.

The caller submits the isochronous transfers for an endpoint before starting its stream
(libfreenect's order), so the first packets are not lost.
"""
from __future__ import annotations

from .modes import MIRROR_REG, MODES, STREAM_OFF, StreamMode
from .protocol import CameraProtocol

REG_IR_BRIGHTNESS = 0x15
CMOS_FLAGS = 0x0106
CMOS_SHUTTER_WIDTH = 0x0009
FLAG_AUTO_EXPOSURE = 1 << 14
FLAG_ANTI_FLICKER = 1 << 7
FLAG_AUTO_WHITE_BALANCE = 1 << 1
US_PER_SHUTTER_ROW_BAYER = 54.21   # empirical (doc 2.4)


def start_stream(proto: CameraProtocol, mode: StreamMode) -> None:
    """Program ``mode`` and switch it on, mirroring off."""
    for reg, value in mode.setup:
        proto.write_register(reg, value)
    proto.write_register(*mode.on)
    proto.write_register(MIRROR_REG[mode.stream], 0)


def stop_stream(proto: CameraProtocol, stream: str) -> None:
    proto.write_register(*STREAM_OFF[stream])


def switch_video(proto: CameraProtocol, to: str) -> StreamMode:
    """Switch the video endpoint between ``ir`` and ``rgb`` (they share endpoint 0x81)."""
    if to not in ("ir", "rgb"):
        raise ValueError(f"switch_video: video stream must be 'ir' or 'rgb', got {to!r}")
    stop_stream(proto, to)
    mode = MODES[to]
    start_stream(proto, mode)
    return mode


def set_ir_brightness(proto: CameraProtocol, level: int) -> None:
    """IR projector brightness, 1 (dim) .. 50 (the camera's range)."""
    if not 1 <= int(level) <= 50:
        raise ValueError(f"IR projector brightness must be 1..50, got {level}")
    proto.write_register(REG_IR_BRIGHTNESS, int(level))


def set_color_auto(proto: CameraProtocol, auto_exposure: bool | None = None,
                   auto_white_balance: bool | None = None) -> int:
    """Set or clear the RGB sensor's auto-exposure / auto-white-balance flags; returns the new flags."""
    flags = old = proto.read_cmos(CMOS_FLAGS)
    for on, bit in ((auto_exposure, FLAG_AUTO_EXPOSURE), (auto_white_balance, FLAG_AUTO_WHITE_BALANCE)):
        if on is not None:
            flags = (flags | bit) if on else (flags & ~bit)
    if flags != old:
        proto.write_cmos(CMOS_FLAGS, flags)
    return flags


def lock_exposure(proto: CameraProtocol) -> dict:
    """Freeze RGB exposure and white balance where auto settled them (the paper needs fixed
    exposure). Returns what was locked: flags and the exposure in microseconds (Bayer)."""
    flags = set_color_auto(proto, auto_exposure=False, auto_white_balance=False)
    width = proto.read_cmos(CMOS_SHUTTER_WIDTH)
    return {"cmos_flags": flags, "shutter_width": width,
            "exposure_us": round(width * US_PER_SHUTTER_ROW_BAYER, 1), "locked": True}
