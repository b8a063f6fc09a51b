"""Frame assembly from isochronous packets: loss detection, reordering, resync, timestamps.

Every packet's 8-bit sequence number is unwrapped into a running packet count. Once synced
on a start-of-frame packet, that count places each packet on a fixed grid of
``packets_per_frame`` slots per frame, so a lost start or end packet does not lose the frame.
The packet's flag must agree with its grid slot (slot 0 = SOF, last slot = EOF, else MOF).

- Holes (packets lost within ``max_gap``): the frame is delivered with ``lost_packets`` > 0
  and the missing bytes set to ``hole_byte`` (0xFF for depth, so holes decode to 2047).
- Packets up to ``max_late`` behind (reordered) fill their hole if the frame is still open;
  a frame with holes stays open until the next frame has advanced ``max_late`` slots.
- A packet that fits nowhere (gap too big, flag disagrees with its slot) is suspect; two
  suspects in a row, or a start-of-frame packet that disagrees, mean the grid is no longer
  trustworthy: the open frames are dropped (counted in ``frames_dropped_before`` of the
  next delivered frame and in the stats) and assembly resynchronises at the next SOF.
  Frames that went by entirely while unsynced (a burst took their start packet) are counted
  too, from the device timestamps and the frame period learnt from consecutive frames.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterable

from .modes import HEADER_BYTES, StreamMode
from .packets import EOF, HEADER, MAGIC, MOF, SOF


@dataclass
class AssembledFrame:
    """One frame's wire bytes (``mode.frame_bytes`` long) and how it arrived."""

    stream: str
    data: bytes
    device_ts: int           # timestamp of the EOF packet (or the last packet received)
    host_time: float         # clock() when the frame was completed
    lost_packets: int = 0
    short_packets: int = 0
    frames_dropped_before: int = 0

    @property
    def damaged(self) -> bool:
        return self.lost_packets > 0 or self.short_packets > 0


@dataclass
class AssemblerStats:
    packets: int = 0
    bad_headers: int = 0        # too short, no magic, wrong stream, unknown flag
    unsynced: int = 0           # ignored while waiting for a start of frame
    duplicates: int = 0
    late_filled: int = 0        # reordered packets that filled a hole
    late_dropped: int = 0       # reordered packets whose frame was already delivered
    oversize: int = 0
    suspects: int = 0
    resyncs: int = 0
    frames: int = 0
    damaged_frames: int = 0
    dropped_frames: int = 0
    lost_packets: int = 0


class _Partial:
    __slots__ = ("buf", "got", "n_got", "ts", "short")

    def __init__(self, size: int, n: int, hole_byte: int):
        self.buf = bytearray([hole_byte]) * size if hole_byte else bytearray(size)
        self.got = bytearray(n)
        self.n_got = 0
        self.ts = 0
        self.short = 0


class FrameAssembler:
    """Assemble one stream's packets into frames; ``on_frame`` is called for each frame."""

    def __init__(self, mode: StreamMode, on_frame: Callable[[AssembledFrame], None],
                 max_gap: int = 32, max_late: int = 8, clock: Callable[[], float] = time.monotonic):
        self.mode = mode
        self.on_frame = on_frame
        self.max_gap, self.max_late = max_gap, max_late
        self.clock = clock
        self.stats = AssemblerStats()
        self._n = mode.packets_per_frame
        self._P = mode.payload_bytes
        self._last_size = mode.last_payload_bytes
        self._flag = mode.flag
        self._hole = 0xFF if mode.stream == "depth" else 0x00
        self._synced = False
        self._seq = 0          # sequence number of the newest accepted packet
        self._abs = 0          # its unwrapped count, relative to the sync packet
        self._open: dict[int, _Partial] = {}
        self._delivered_upto = -1   # highest frame number delivered or dropped
        self._suspect = 0
        self._dropped_pending = 0
        # Frames lost while unsynced (their start packet gone) are counted from the device
        # clock: the frame period is learnt from consecutive frames, never assumed.
        self._period: int | None = None
        self._last_ts: int | None = None       # device timestamp of the last frame delivered or dropped
        self._last_fno: int | None = None

    # -- public -------------------------------------------------------------------------
    def feed(self, pkt: bytes | memoryview) -> None:
        """One packet as received (header + payload). Never raises on bad input."""
        st = self.stats
        st.packets += 1
        if len(pkt) < HEADER_BYTES:
            st.bad_headers += 1
            return
        magic, _pad, flag, _unk, seq, _len, ts = HEADER.unpack_from(pkt)
        kind = flag & 0x0F
        if magic != MAGIC or (flag & 0xF0) != self._flag or kind not in (SOF, MOF, EOF):
            st.bad_headers += 1
            return
        if not self._synced:
            if kind != SOF:
                st.unsynced += 1
                return
            self._sync(seq, ts)
            self._place(0, 0, pkt, ts, kind, 1)
            return
        d = ((seq - self._seq + 128) & 0xFF) - 128
        if d == 0:
            st.duplicates += 1
            return
        a = self._abs + d
        fno, pos = divmod(a, self._n)
        want = SOF if pos == 0 else (EOF if pos == self._n - 1 else MOF)
        if d > self.max_gap or d < -self.max_late or kind != want:
            st.suspects += 1
            self._suspect += 1
            if kind == SOF or self._suspect >= 2:
                self._drop_open()
                self._synced = False
                if kind == SOF:
                    self._sync(seq, ts)
                    self._place(0, 0, pkt, ts, kind, 1)
            return
        self._suspect = 0
        if d > 0:
            self._seq, self._abs = seq, a
        self._place(fno, pos, pkt, ts, kind, d)

    def feed_many(self, packets: Iterable[bytes | memoryview]) -> None:
        for p in packets:
            self.feed(p)

    def flush(self) -> None:
        """Deliver what is still open (stream stopping): frames with holes go out flagged."""
        for k in sorted(self._open):
            self._deliver(k)

    # -- internals ----------------------------------------------------------------------
    def _sync(self, seq: int, ts: int) -> None:
        if self._period and self._last_ts is not None:
            # frames whose every packet we ignored since the last one we know of
            gap = round(((ts - self._last_ts) & 0xFFFFFFFF) / self._period) - 1
            if 0 < gap < 0x8000_0000 // self._period:
                self.stats.dropped_frames += gap
                self._dropped_pending += gap
        self._last_fno = None
        self._synced = True
        self._seq, self._abs = seq, 0
        self._open.clear()
        self._delivered_upto = -1
        self._suspect = 0
        self.stats.resyncs += 1

    def _place(self, fno: int, pos: int, pkt, ts: int, kind: int, d: int) -> None:
        st = self.stats
        frame = self._open.get(fno)
        if frame is None:
            if fno <= self._delivered_upto:
                st.late_dropped += 1
                return
            frame = self._open[fno] = _Partial(self.mode.frame_bytes, self._n, self._hole)
        if frame.got[pos]:
            st.duplicates += 1
            return
        size = len(pkt) - HEADER_BYTES
        expect = self._last_size if pos == self._n - 1 else self._P
        if size > expect:
            st.oversize += 1
            return
        if size < expect:
            frame.short += 1
        off = pos * self._P
        frame.buf[off:off + size] = pkt[HEADER_BYTES:]
        frame.got[pos] = 1
        frame.n_got += 1
        if d < 0:
            st.late_filled += 1
        else:
            frame.ts = ts
        if frame.n_got == self._n:
            self._deliver(fno)
        # Older frames with holes are given up once this one is past the reorder window.
        if d > 0 and len(self._open) > 1:
            for old in sorted(k for k in self._open if k < fno):
                if old < fno - 1 or pos >= self.max_late:
                    self._deliver(old)

    def _drop_open(self) -> None:
        n = len(self._open)
        self.stats.dropped_frames += n
        self._dropped_pending += n
        for fno in sorted(self._open):
            self._known(fno, self._open[fno].ts)
        self._open.clear()

    def _known(self, fno: int, ts: int) -> None:
        """A frame is done with (delivered or dropped): learn the frame period from it."""
        if self._last_fno is not None and fno == self._last_fno + 1 and self._last_ts is not None:
            step = (ts - self._last_ts) & 0xFFFFFFFF
            if 0 < step < 0x8000_0000:
                self._period = step
        self._last_fno, self._last_ts = fno, ts

    def _deliver(self, fno: int) -> None:
        fr = self._open.pop(fno)
        st = self.stats
        lost = self._n - fr.n_got
        out = AssembledFrame(self.mode.stream, bytes(fr.buf), fr.ts, self.clock(), lost, fr.short,
                             self._dropped_pending)
        self._dropped_pending = 0
        self._known(fno, fr.ts)
        self._delivered_upto = max(self._delivered_upto, fno)
        st.frames += 1
        st.lost_packets += lost
        if out.damaged:
            st.damaged_frames += 1
        self.on_frame(out)
