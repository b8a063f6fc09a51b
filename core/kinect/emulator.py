"""A Kinect v1 played from the device's side, at the transfer level.

The driver's protocol, stream, motor and device code runs unchanged on
:class:`EmulatedTransport`; only the transport is swapped. The emulator

- answers camera commands (doc section 2) with well-formed replies, keeps the register file,
  and starts/stops streams when the stream registers are written in a valid mode;
- cuts frames into packets with the real 12-byte headers (doc 3.3), per-stream sequence
  numbers and a 60 MHz device clock, and hands them to the host in transfers;
- plays the 1414 motor device (control transfers) and the 1473/K4W audio-device motor
  commands (bulk);
- injects faults on demand: packet loss, reordering, corrupt headers, stalls, disconnects,
  and malformed/late/stale command replies.

Frames come per stream from a callable ``index -> frame`` or an iterable of frames (an
iterable ending means the device stops sending that stream). A frame is wire bytes, or an
array packed the way the device would (:func:`to_wire`); see :func:`feed_from_recording`
and :func:`feed_from_virtual` for recordings and the virtual Kinect.
"""
from __future__ import annotations

import random
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import numpy as np

from .decode import mosaic_grbg, pack_bits
from .errors import DeviceGone, TransportTimeout
from .modes import BAYER, DEPTH_11, EP_DEPTH, EP_VIDEO, IR_10, StreamMode
from .packets import EOF, MOF, SOF, make_packet
from .protocol import REPLY_MAGIC, REQUEST_MAGIC
from .registration import DEFAULT_ZERO_PLANE, pack_fixed_params, pack_pad_info, pack_reg_info

TICKS_PER_FRAME = 2_000_000        # ~60 MHz device clock at 30 fps (doc 3.3, derived)
FRAME_PERIOD_S = 1 / 30


def to_wire(stream: str, frame) -> bytes:
    """A frame as the device sends it: bytes pass through; depth/IR (H, W) uint16 are packed
    11/10-bit MSB-first; rgb (H, W) uint8 is the GRBG mosaic, (H, W, 3) uint8 is mosaicked."""
    if isinstance(frame, (bytes, bytearray, memoryview)):
        return bytes(frame)
    a = np.asarray(frame)
    if stream == "depth":
        return pack_bits(a, 11)
    if stream == "ir":
        return pack_bits(a, 10)
    if stream == "rgb":
        return (mosaic_grbg(a) if a.ndim == 3 else a).astype(np.uint8).tobytes()
    raise ValueError(f"to_wire: unknown stream {stream!r}")


def feed_from_recording(source) -> dict[str, list]:
    """Per-stream frame lists from a FrameSource (e.g. a RecordingSource), in order."""
    out: dict[str, list] = {"depth": [], "ir": [], "rgb": []}
    for fr in source.frames():
        out[fr.stream].append(fr.data)
    return out


def feed_from_virtual(raw_frames: Iterable) -> dict[str, list]:
    """Per-stream wire-frame lists from ``VirtualKinect(...).raw_frames()``: items are
    ``(stream, t, bytes)`` / ``(stream, bytes)`` tuples or objects with ``.stream`` and ``.data``."""
    out: dict[str, list] = {"depth": [], "ir": [], "rgb": []}
    for item in raw_frames:
        stream, data = (item[0], item[-1]) if isinstance(item, tuple) else (item.stream, item.data)
        out[stream].append(to_wire(stream, data))
    return out


@dataclass
class Faults:
    """What goes wrong. Rates are per packet; reply faults count down per reply."""

    loss: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    seed: int = 0
    disconnect_after_frames: int | None = None   # frames sent (all streams), then mid-frame unplug
    not_ready_polls: int = 0      # each reply is preceded by this many empty IN polls
    junk_polls: int = 0           # next n IN polls return 512 junk bytes (USB 3 host quirk)
    bad_reply_magic: int = 0      # next n replies have a broken magic
    stale_tag: int = 0            # next n replies carry the previous tag first
    reply_lost: int = 0           # next n requests get no reply at all


@dataclass
class SentFrame:
    """What the emulator sent for one frame: positions are packet slots within the frame."""

    stream: str
    slot: int              # device frame slot (depth and IR of one slot share a timestamp)
    index: int             # index into that stream's feed
    device_ts: int
    lost: list[int] = field(default_factory=list)
    corrupted: list[int] = field(default_factory=list)
    complete: bool = True  # False when the device was unplugged mid-frame


# Stream registers -> (on value, mode, the mode registers that must hold before it starts).
_STREAM_ON = {
    (0x06, 2): DEPTH_11,
    (0x05, 1): BAYER,
    (0x05, 3): IR_10,
}


class EmulatedKinect:
    """The device. ``speed``: None streams as fast as the host takes packets (depth and video
    kept in lockstep per frame slot); a number paces frames at ``30 * speed`` per second."""

    def __init__(self, frames: Mapping[str, Callable[[int], object] | Iterable], model: str = "1414",
                 faults: Faults | None = None, speed: float | None = None, serial: str = "EMU0000000000001",
                 zero_plane: dict | None = None, reg_info: dict | None = None,
                 pad_info: tuple[int, int, int] = (0, 0, 0), const_shift: int = 200,
                 gravity_counts: tuple[int, int, int] = (0, 819, 0), packets_per_transfer: int = 16):
        self.model, self.serial = model, serial
        self.faults = faults or Faults()
        self.speed = speed
        self.ppt = packets_per_transfer
        self.registers: dict[int, int] = {}
        self.cmos: dict[int, int] = {0x0106: (1 << 14) | (1 << 7) | (1 << 1), 0x0009: 400}
        self.zero_plane = dict(DEFAULT_ZERO_PLANE if zero_plane is None else zero_plane)
        self.reg_info = dict(reg_info or {})
        self.pad_info, self.const_shift = pad_info, const_shift
        self.tilt_half_deg, self.led = 0, None
        self.gravity_counts = gravity_counts
        self.errors: list[str] = []        # protocol mistakes the driver made
        self.commands: list[tuple[int, bytes]] = []
        self.sent: dict[str, list[SentFrame]] = {"depth": [], "ir": [], "rgb": []}
        self.gone = False
        self.rng = random.Random(self.faults.seed)
        self._feeds = {k: (v if callable(v) else iter(v)) for k, v in frames.items()}
        self._feed_index = {k: 0 for k in ("depth", "ir", "rgb")}
        self.exhausted = {k: threading.Event() for k in ("depth", "ir", "rgb")}
        self._replies: list[bytes] = []
        self._polls_before_reply = 0
        self._last_tag = 0
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._streaming: dict[int, StreamMode | None] = {EP_DEPTH: None, EP_VIDEO: None}
        self._hosts: dict[int, tuple] = {}       # endpoint -> (on_packets, on_end, handle)
        self._seq = {EP_DEPTH: 0, EP_VIDEO: 0}
        self._slot_done = {EP_DEPTH: -1, EP_VIDEO: -1}
        self._idle = {EP_DEPTH: False, EP_VIDEO: False}   # feed exhausted: not in lockstep
        self._next_slot = {EP_DEPTH: 0, EP_VIDEO: 0}
        self._stall_until = 0.0
        self._stall_skip = {EP_DEPTH: 0, EP_VIDEO: 0}
        self._frames_sent = 0
        self._t0 = time.monotonic()
        self._audio_replies: list[bytes] = []
        self._threads = [threading.Thread(target=self._iso_loop, args=(ep,), daemon=True,
                                          name=f"kinect-emulator-{ep:02x}") for ep in (EP_DEPTH, EP_VIDEO)]
        self._closed = False
        for t in self._threads:
            t.start()

    # -- host-facing transports ------------------------------------------------------------
    def transport(self, role: str = "camera") -> "EmulatedTransport":
        """``role``: camera, motor (1414 only) or audio."""
        if role == "motor" and self.model != "1414":
            raise ValueError(f"model {self.model} has no motor device")
        return EmulatedTransport(self, role)

    # -- fault triggers --------------------------------------------------------------------
    def disconnect(self) -> None:
        """Unplug now: streams end with DeviceGone, transfers raise it."""
        with self._cv:
            if self.gone:
                return
            self.gone = True
            hosts = list(self._hosts.items())
            self._hosts.clear()
            self._cv.notify_all()
        for ep, (on_packets, on_end, handle) in hosts:
            handle._end(DeviceGone(f"iso endpoint 0x{ep:02x}: the Kinect was disconnected"))

    def stall(self, seconds: float) -> None:
        """The host misses ``seconds`` of stream: nothing arrives for that long, and the packets
        the device sent meanwhile are gone (their sequence numbers are skipped)."""
        with self._cv:
            self._stall_until = time.monotonic() + seconds
            n = max(1, round(seconds / FRAME_PERIOD_S))
            for ep in self._stall_skip:
                self._stall_skip[ep] += n

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        for t in self._threads:
            t.join(2.0)

    # -- camera commands -------------------------------------------------------------------
    def _command(self, data: bytes) -> None:
        if len(data) < 8 or data[:2] != REQUEST_MAGIC:
            self.errors.append(f"request without GM header: {data[:8].hex()}")
            return
        words, cmd, tag = struct.unpack_from("<HHH", data, 2)
        payload = data[8:]
        if len(payload) != 2 * words:
            self.errors.append(f"command 0x{cmd:02x}: length field {words} words, payload {len(payload)} bytes")
        self.commands.append((cmd, payload))
        u16 = list(struct.unpack(f"<{len(payload) // 2}H", payload[:len(payload) // 2 * 2]))
        reply = self._answer(cmd, u16)
        f = self.faults
        if f.reply_lost > 0:
            f.reply_lost -= 1
            return
        out = REPLY_MAGIC + struct.pack("<HHH", len(reply) // 2, cmd, tag) + reply
        if f.bad_reply_magic > 0:
            f.bad_reply_magic -= 1
            out = b"XX" + out[2:]
        replies = [out]
        if f.stale_tag > 0:
            f.stale_tag -= 1
            replies.insert(0, REPLY_MAGIC + struct.pack("<HHH", len(reply) // 2, cmd, (tag - 1) & 0xFFFF) + reply)
        self._replies = replies
        self._polls_before_reply = f.not_ready_polls
        self._last_tag = tag

    def _answer(self, cmd: int, a: list[int]) -> bytes:
        if cmd == 0x02:
            return struct.pack("<HH", 0, self.registers.get(a[0], 0))
        if cmd == 0x03:
            self._write_register(a[0], a[1])
            return struct.pack("<H", 0)
        if cmd == 0x04:
            return pack_fixed_params(self.zero_plane, 322 if self.model == "1414" else 334)
        if cmd == 0x16:
            param = a[0]
            if param == 0x40:
                return pack_reg_info(self.reg_info)
            if param == 0x41:
                return pack_pad_info(*self.pad_info)
            if param == 0x00:
                return struct.pack("<HH", 0, self.const_shift)
            self.errors.append(f"ALGORITHM_PARAMS 0x{param:02x} unknown")
            return struct.pack("<H", 0)
        if cmd == 0x95:
            reg = a[1] & 0x7FFF
            if a[1] & 0x8000:
                self.cmos[reg] = a[2]
            return struct.pack("<HHH", 0, reg, self.cmos.get(reg, 0))
        self.errors.append(f"unknown command 0x{cmd:02x}")
        return b""

    def _write_register(self, reg: int, value: int) -> None:
        with self._cv:
            self.registers[reg] = value
            if reg in (0x05, 0x06):
                ep = EP_DEPTH if reg == 0x06 else EP_VIDEO
                if value == 0:
                    self._streaming[ep] = None
                else:
                    mode = _STREAM_ON.get((reg, value))
                    bad = [f"0x{r:02x}={self.registers.get(r)}" for r, v in mode.setup
                           if r != mode.on[0] and self.registers.get(r) != v] if mode else ["unknown mode"]
                    if bad:
                        self.errors.append(f"stream register 0x{reg:02x} <- {value} with {', '.join(bad)}")
                    else:
                        self._idle[ep] = False
                        if self._streaming[ep] is None:
                            others = [s for e, s in self._next_slot.items() if e != ep and self._streaming[e]]
                            self._next_slot[ep] = max([self._next_slot[ep], *others])
                        self._streaming[ep] = mode
            self._cv.notify_all()

    def _control_in(self, length: int) -> bytes:
        f = self.faults
        if f.junk_polls > 0:
            f.junk_polls -= 1
            return bytes(self.rng.getrandbits(8) for _ in range(0x200))[:length]
        if self._polls_before_reply > 0:
            self._polls_before_reply -= 1
            return b""
        if not self._replies:
            return b""
        return self._replies.pop(0)[:length]

    # -- motor (1414) and audio-device motor (1473/K4W) -------------------------------------
    def _accel_counts(self) -> tuple[int, int, int]:
        ang = np.radians(self.tilt_half_deg / 2)
        gx, gy, gz = self.gravity_counts
        return (gx, int(round(gy * np.cos(ang) - gz * np.sin(ang))), int(round(gy * np.sin(ang) + gz * np.cos(ang))))

    def _motor_control(self, bm: int, req: int, value: int, data_or_length):
        if bm == 0x40 and req == 0x31:
            self.tilt_half_deg = struct.unpack("<h", struct.pack("<H", value & 0xFFFF))[0]
            return 0
        if bm == 0x40 and req == 0x06:
            self.led = value
            return 0
        if bm == 0xC0 and req == 0x32:
            x, y, z = self._accel_counts()
            return (b"\x00\x00" + struct.pack(">hhh", x, y, z) + struct.pack("<bB", self.tilt_half_deg, 0))[:data_or_length]
        if bm == 0xC0 and req == 0x10:
            return b"\x22"
        self.errors.append(f"motor: unknown control 0x{bm:02x}/0x{req:02x}")
        return 0 if bm < 0x80 else b""

    def _audio_write(self, data: bytes) -> int:
        magic, tag = struct.unpack_from("<II", data)
        if magic != 0x06022009:
            self.errors.append(f"audio: bad command magic 0x{magic:08x}")
            return len(data)
        arg1, cmd = struct.unpack_from("<II", data, 8)
        status = struct.pack("<III", 0x0A6FE000, tag, 0)
        if cmd == 0x10:
            self.led = struct.unpack_from("<I", data, 16)[0]
        elif cmd == 0x803B:
            self.tilt_half_deg = 2 * struct.unpack_from("<i", data, 16)[0]
        elif cmd == 0x8032:
            x, y, z = self._accel_counts()
            body = bytes(16) + struct.pack("<iiii", x, y, z, self.tilt_half_deg // 2)
            self._audio_replies.append(body + bytes(arg1 - len(body)))
        else:
            self.errors.append(f"audio: unknown command 0x{cmd:x}")
        self._audio_replies.append(status)
        return len(data)

    # -- isochronous side ------------------------------------------------------------------
    def _attach(self, ep: int, handle: "_EmulatedIso") -> None:
        with self._cv:
            if self.gone:
                raise DeviceGone(f"iso endpoint 0x{ep:02x}: device gone")
            self._hosts[ep] = (handle.on_packets, handle.on_end, handle)
            self._cv.notify_all()

    def _detach(self, ep: int, handle) -> None:
        with self._cv:
            if self._hosts.get(ep, (None, None, None))[2] is handle:
                del self._hosts[ep]
            self._cv.notify_all()

    def _next_frame(self, stream: str) -> bytes | None:
        feed = self._feeds.get(stream)
        if feed is None:
            return None
        k = self._feed_index[stream]
        try:
            fr = feed(k) if callable(feed) else next(feed)
        except (StopIteration, IndexError):
            fr = None
        if fr is None:
            self.exhausted[stream].set()
            return None
        self._feed_index[stream] = k + 1
        return to_wire(stream, fr)

    def _wait_turn(self, ep: int, slot: int) -> bool:
        """Block until this endpoint may send frame ``slot``; False when it should not."""
        with self._cv:
            while True:
                if self._closed or self.gone:
                    return False
                mode = self._streaming[ep]
                if mode is None or ep not in self._hosts:
                    return False
                if self.speed is not None:
                    break
                # lockstep: wait for the other running stream to finish the previous slot
                others = [e for e in self._streaming
                          if e != ep and self._streaming[e] and e in self._hosts and not self._idle[e]]
                if all(self._slot_done[e] >= slot - 1 for e in others):
                    break
                self._cv.wait(0.05)
        if self.speed is not None:
            due = self._t0 + slot * FRAME_PERIOD_S / self.speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return True

    def _iso_loop(self, ep: int) -> None:
        while True:
            with self._cv:
                while not self._closed and not (self._streaming[ep] and ep in self._hosts and not self.gone):
                    self._cv.wait(0.1)
                if self._closed:
                    return
                mode = self._streaming[ep]
                slot = self._next_slot[ep]
            if not self._wait_turn(ep, slot):
                continue
            if self.speed is not None and slot < int((time.monotonic() - self._t0) * 30 * self.speed) - 1:
                # a paced device does not wait for a late host: catch up to the clock
                with self._cv:
                    self._next_slot[ep] = int((time.monotonic() - self._t0) * 30 * self.speed)
                continue
            with self._cv:
                skip = self._stall_skip[ep]
                self._stall_skip[ep] = 0
                stall_left = self._stall_until - time.monotonic()
            if skip:
                # the device keeps sending while the host is away: those frames are lost
                for _ in range(skip):
                    self._next_frame(mode.stream)
                self._seq[ep] = (self._seq[ep] + skip * mode.packets_per_frame) & 0xFF
                slot += skip
                if stall_left > 0:
                    time.sleep(stall_left)
            data = self._next_frame(mode.stream)
            if data is None:
                with self._cv:
                    self._idle[ep] = True
                    self._cv.notify_all()
                    self._cv.wait(0.05)
                continue
            if len(data) != mode.frame_bytes:
                self.errors.append(f"feed {mode.stream} frame {self._feed_index[mode.stream] - 1}: "
                                   f"{len(data)} bytes, mode needs {mode.frame_bytes}")
                continue
            self._send_frame(ep, mode, slot, data)
            with self._cv:
                self._slot_done[ep] = slot
                self._next_slot[ep] = slot + 1
                self._cv.notify_all()

    def _send_frame(self, ep: int, mode: StreamMode, slot: int, data: bytes) -> None:
        f, rng = self.faults, self.rng
        ts = (slot * TICKS_PER_FRAME + 0x1000) & 0xFFFFFFFF
        rec = SentFrame(mode.stream, slot, self._feed_index[mode.stream] - 1, ts)
        n, P = mode.packets_per_frame, mode.payload_bytes
        unplug_at = None
        if f.disconnect_after_frames is not None and self._frames_sent >= f.disconnect_after_frames:
            unplug_at = n // 2
        pkts: list[bytes] = []
        for k in range(n):
            if unplug_at is not None and k == unplug_at:
                break
            kind = SOF if k == 0 else (EOF if k == n - 1 else MOF)
            pkt = make_packet(mode.flag, kind, self._seq[ep], ts, data[k * P:(k + 1) * P])
            self._seq[ep] = (self._seq[ep] + 1) & 0xFF
            if f.loss and rng.random() < f.loss:
                rec.lost.append(k)
                continue
            if f.corrupt and rng.random() < f.corrupt:
                rec.corrupted.append(k)
                pkt = bytes(rng.getrandbits(8) for _ in range(12)) + pkt[12:]
            pkts.append(pkt)
        if f.reorder:
            for j in range(len(pkts) - 1):
                if rng.random() < f.reorder:
                    pkts[j], pkts[j + 1] = pkts[j + 1], pkts[j]
        for j in range(0, len(pkts), self.ppt):
            with self._cv:
                host = self._hosts.get(ep)
            if host is None:
                break
            host[0]([memoryview(p) for p in pkts[j:j + self.ppt]])
        rec.complete = unplug_at is None
        self.sent[mode.stream].append(rec)
        self._frames_sent += 1
        if unplug_at is not None:
            self.disconnect()


class _EmulatedIso:
    def __init__(self, dev: EmulatedKinect, ep: int, on_packets, on_end):
        self.dev, self.ep, self.on_packets, self.on_end = dev, ep, on_packets, on_end
        self._ended = False
        self._lock = threading.Lock()
        dev._attach(ep, self)

    def _end(self, err) -> None:
        with self._lock:
            if self._ended:
                return
            self._ended = True
        self.on_end(err)

    def stop(self) -> None:
        self.dev._detach(self.ep, self)
        self._end(None)


class EmulatedTransport:
    """The :class:`~.transport.Transport` of one emulated sub-device."""

    def __init__(self, dev: EmulatedKinect, role: str):
        self.dev, self.role, self.name = dev, role, f"emulated {role}"

    def _check(self, what: str) -> None:
        if self.dev.gone:
            raise DeviceGone(f"{what} on {self.name}: the device is gone")

    def control(self, bm_request_type, request, value, index, data_or_length, timeout_ms=500):
        self._check(f"control 0x{bm_request_type:02x}/0x{request:02x}")
        d = self.dev
        with d._lock:
            if self.role == "motor":
                return d._motor_control(bm_request_type, request, value, data_or_length)
            if self.role != "camera":
                raise TransportTimeout(f"{self.name}: no control requests emulated")
            if bm_request_type == 0x40 and request == 0:
                d._command(bytes(data_or_length))
                return len(data_or_length)
            if bm_request_type == 0xC0 and request == 0:
                return d._control_in(int(data_or_length))
        d.errors.append(f"camera: unexpected control 0x{bm_request_type:02x}/0x{request:02x}")
        return 0 if bm_request_type < 0x80 else b""

    def bulk_write(self, endpoint, data, timeout_ms=250):
        self._check(f"bulk write 0x{endpoint:02x}")
        if self.role != "audio" or endpoint != 0x01:
            raise TransportTimeout(f"{self.name}: bulk OUT 0x{endpoint:02x} not emulated")
        with self.dev._lock:
            return self.dev._audio_write(bytes(data))

    def bulk_read(self, endpoint, length, timeout_ms=250):
        self._check(f"bulk read 0x{endpoint:02x}")
        with self.dev._lock:
            if self.role != "audio" or endpoint != 0x81 or not self.dev._audio_replies:
                raise TransportTimeout(f"{self.name}: bulk read 0x{endpoint:02x} timed out")
            return self.dev._audio_replies.pop(0)[:length]

    def start_iso(self, endpoint, on_packets, on_end, n_transfers=16, packets_per_transfer=16):
        self._check(f"iso 0x{endpoint:02x}")
        if self.role != "camera" or endpoint not in (EP_DEPTH, EP_VIDEO):
            raise ValueError(f"{self.name}: no iso endpoint 0x{endpoint:02x}")
        return _EmulatedIso(self.dev, endpoint, on_packets, on_end)

    def close(self) -> None:
        pass
