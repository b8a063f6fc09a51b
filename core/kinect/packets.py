"""The 12-byte isochronous packet header (protocol doc 3.3).

Layout: magic "RB", pad, flag (stream nibble | 1 SOF, 2 MOF, 5 EOF), unknown byte, sequence
number (wraps at 256), packet length (big-endian, unverified on hardware so only reported),
device timestamp (little-endian u32).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from .modes import HEADER_BYTES

MAGIC = b"RB"
SOF, MOF, EOF = 1, 2, 5
KINDS = (SOF, MOF, EOF)
# magic, pad, flag, unk, seq, length (byte-swapped below), timestamp
HEADER = struct.Struct("<2sBBBBHI")


@dataclass(frozen=True)
class PacketHeader:
    stream_flag: int   # 0x70 depth, 0x80 video
    kind: int          # SOF, MOF or EOF
    seq: int
    length: int        # declared total length, header included
    timestamp: int


def parse_header(pkt: bytes | memoryview) -> PacketHeader | None:
    """The header of one packet, or None when it is too short, lacks the magic or has an unknown flag."""
    if len(pkt) < HEADER_BYTES:
        return None
    magic, _pad, flag, _unk, seq, length_le, ts = HEADER.unpack_from(pkt)
    if magic != MAGIC or (flag & 0x0F) not in KINDS:
        return None
    return PacketHeader(flag & 0xF0, flag & 0x0F, seq, ((length_le & 0xFF) << 8) | (length_le >> 8), ts)


def make_packet(stream_flag: int, kind: int, seq: int, timestamp: int, payload: bytes) -> bytes:
    """One wire packet (the emulator's side of :func:`parse_header`)."""
    n = HEADER_BYTES + len(payload)
    return HEADER.pack(MAGIC, 0, stream_flag | kind, 0x42, seq & 0xFF,
                       ((n & 0xFF) << 8) | (n >> 8), timestamp & 0xFFFFFFFF) + payload
