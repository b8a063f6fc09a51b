"""Stream modes: geometry of each wire format and the registers that select it (doc 2.4-2.7, 3.4)."""
from __future__ import annotations

from dataclasses import dataclass

HEADER_BYTES = 12
EP_VIDEO = 0x81
EP_DEPTH = 0x82
FLAG_DEPTH = 0x70
FLAG_VIDEO = 0x80


@dataclass(frozen=True)
class StreamMode:
    """One wire format. ``setup`` are the (register, value) writes before the stream-on write."""

    stream: str               # recording stream name: depth, ir, rgb
    width: int
    height: int
    bits: int                 # bits per pixel on the wire
    fps: int
    endpoint: int
    flag: int                 # high nibble of packet flag byte
    packet_bytes: int         # full packet including the 12-byte header
    setup: tuple[tuple[int, int], ...]
    on: tuple[int, int]       # (register, value) that starts it

    @property
    def frame_bytes(self) -> int:
        return self.width * self.height * self.bits // 8

    @property
    def payload_bytes(self) -> int:
        return self.packet_bytes - HEADER_BYTES

    @property
    def packets_per_frame(self) -> int:
        return -(-self.frame_bytes // self.payload_bytes)

    @property
    def last_payload_bytes(self) -> int:
        return self.frame_bytes - (self.packets_per_frame - 1) * self.payload_bytes


DEPTH_11 = StreamMode("depth", 640, 480, 11, 30, EP_DEPTH, FLAG_DEPTH, 1760,
                      setup=((0x105, 0), (0x06, 0), (0x12, 3), (0x13, 1), (0x14, 0x1E)), on=(0x06, 2))
IR_10 = StreamMode("ir", 640, 488, 10, 30, EP_VIDEO, FLAG_VIDEO, 1920,
                   setup=((0x19, 0), (0x1A, 1), (0x1B, 0x1E), (0x105, 0)), on=(0x05, 3))
BAYER = StreamMode("rgb", 640, 480, 8, 30, EP_VIDEO, FLAG_VIDEO, 1920,
                   setup=((0x0C, 0), (0x0D, 1), (0x0E, 0x1E)), on=(0x05, 1))
MODES = {"depth": DEPTH_11, "ir": IR_10, "rgb": BAYER}

# Written after the stream-on register: mirroring off (depth 0x17, colour 0x47, IR 0x48).
MIRROR_REG = {"depth": 0x17, "rgb": 0x47, "ir": 0x48}
STREAM_OFF = {"depth": (0x06, 0), "ir": (0x05, 0), "rgb": (0x05, 0)}
