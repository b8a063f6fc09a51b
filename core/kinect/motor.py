"""Tilt motor, LED and accelerometer (doc section 5).

Model 1414 has a motor device (0x02B0) driven by vendor control requests. Models 1473 and
1517 reach the same functions through bulk commands on the audio device, which only works
once that device runs its (non-redistributable) firmware; otherwise :class:`MotorUnavailable`.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from .errors import KinectError, MotorUnavailable, TransportTimeout

COUNTS_PER_G = 819.0
G = 9.80665
TILT_LIMIT_DEG = 31
AUDIO_MAGIC = 0x06022009
AUDIO_REPLY_MAGIC = 0x0A6FE000


class Led(IntEnum):
    OFF = 0
    GREEN = 1
    RED = 2
    YELLOW = 3
    BLINK_GREEN = 4
    BLINK_RED_YELLOW = 6


# 1414 codes -> audio-device codes (1 off, 2 blink green, 3 green, 4 red; no yellow)
_AUDIO_LED = {Led.OFF: 1, Led.BLINK_GREEN: 2, Led.GREEN: 3, Led.YELLOW: 3, Led.RED: 4, Led.BLINK_RED_YELLOW: 4}


@dataclass
class MotorState:
    """accel_counts: (3,) int, device axes; accel_m_s2 the same in m/s^2; tilt in degrees or
    None while moving; status 0 stopped, 1 at limit, 4 moving."""

    accel_counts: tuple[int, int, int]
    tilt_deg: float | None
    status: int

    @property
    def accel_m_s2(self) -> np.ndarray:
        return np.asarray(self.accel_counts, np.float64) / COUNTS_PER_G * G


def _clamp_tilt(deg: float) -> float:
    if not np.isfinite(deg):
        raise ValueError(f"tilt angle must be finite, got {deg}")
    return float(np.clip(deg, -TILT_LIMIT_DEG, TILT_LIMIT_DEG))


class Motor1414:
    """Control transfers on the 1414's motor device."""

    def __init__(self, transport):
        self.t = transport

    def set_tilt(self, degrees: float) -> None:
        half = int(round(2 * _clamp_tilt(degrees)))
        self.t.control(0x40, 0x31, half & 0xFFFF, 0, b"")

    def set_led(self, led: Led) -> None:
        self.t.control(0x40, 0x06, int(led), 0, b"")

    def read_state(self) -> MotorState:
        buf = self.t.control(0xC0, 0x32, 0, 0, 10)
        if len(buf) < 10:
            raise KinectError(f"motor state read returned {len(buf)} bytes, expected 10")
        x, y, z = struct.unpack_from(">hhh", buf, 2)
        tilt, status = struct.unpack_from("<bB", buf, 8)
        return MotorState((x, y, z), None if tilt == -128 else tilt / 2.0, status)


class MotorAudio:
    """Bulk commands on the 1473/K4W audio device (needs its firmware running)."""

    def __init__(self, transport, firmware_running: bool):
        if not firmware_running:
            raise MotorUnavailable("tilt, LED and accelerometer on Kinect 1473/1517 go through the audio device, "
                                   "whose firmware is not loaded (it cannot be shipped with this add-on); "
                                   "streams work without it")
        self.t = transport
        self.tag = 0

    def _send(self, cmd: int, arg1: int, arg2: int | None) -> int:
        tag = self.tag
        self.tag += 1
        body = struct.pack("<IIII", AUDIO_MAGIC, tag, arg1, cmd)
        if arg2 is not None:
            body += struct.pack("<i", arg2)
        self.t.bulk_write(0x01, body, 250)
        return tag

    def _status(self, what: str) -> None:
        try:
            reply = self.t.bulk_read(0x81, 12, 100)
        except TransportTimeout as e:
            raise KinectError(f"{what}: no status from the audio device") from e
        magic, _tag, status = struct.unpack_from("<III", reply) if len(reply) >= 12 else (0, 0, -1)
        if magic != AUDIO_REPLY_MAGIC or status != 0:
            raise KinectError(f"{what}: audio device answered magic 0x{magic:08x} status {status}")

    def set_tilt(self, degrees: float) -> None:
        self._send(0x803B, 0, int(round(_clamp_tilt(degrees))))
        self._status("set tilt")

    def set_led(self, led: Led) -> None:
        self._send(0x10, 0, _AUDIO_LED[Led(led)])
        self._status("set LED")

    def read_state(self) -> MotorState:
        self._send(0x8032, 0x68, None)
        data = self.t.bulk_read(0x81, 256, 250)
        if len(data) < 32:
            raise KinectError(f"motor state read returned {len(data)} bytes, expected 104")
        x, y, z, tilt = struct.unpack_from("<iiii", data, 16)
        self._status("read motor state")
        clip = lambda v: int(np.clip(v, -32768, 32767))
        return MotorState((clip(x), clip(y), clip(z)), float(tilt), 0)
