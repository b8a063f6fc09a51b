"""KinectDevice: protocol, streams, frame assembly and motor of one Kinect, on any transport."""
from __future__ import annotations

import threading
from typing import Callable

from .assembler import AssembledFrame, FrameAssembler
from .errors import DeviceGone, KinectError, MotorUnavailable
from .models import MODELS, KinectModel
from .modes import EP_DEPTH, EP_VIDEO, MODES, StreamMode
from .motor import Motor1414, MotorAudio
from .protocol import CameraProtocol
from .registration import parse_const_shift, parse_pad_info, parse_reg_info, parse_zero_plane, registration_meta
from .streams import lock_exposure, set_color_auto, set_ir_brightness, start_stream, stop_stream


class KinectDevice:
    """Depth on endpoint 0x82 and IR or RGB on 0x81. Frames go to ``on_frame`` on the
    transport's event thread; errors that end a stream go to ``on_error`` once."""

    def __init__(self, camera, model: KinectModel | str = "1414", motor=None, serial: str = "",
                 source: str = "usb", n_transfers: int = 16, packets_per_transfer: int = 16):
        self.camera = camera
        self.model = MODELS[model] if isinstance(model, str) else model
        self.motor = motor
        self.serial, self.source = serial, source
        self.proto = CameraProtocol(camera)
        self.n_transfers, self.ppt = n_transfers, packets_per_transfer
        self.assemblers: dict[int, FrameAssembler] = {}
        self.modes: dict[int, StreamMode] = {}
        self._iso: dict[int, object] = {}
        self._on_frame: Callable[[AssembledFrame], None] | None = None
        self.on_error: Callable[[Exception], None] | None = None
        self.error: Exception | None = None
        self.final_stats: dict[str, dict] = {}    # assembler counters of streams that ended
        self._lock = threading.Lock()

    # -- opening ------------------------------------------------------------------------
    @classmethod
    def open(cls, index: int = 0, **kw) -> "KinectDevice":
        """The ``index``-th Kinect on the USB bus, camera claimed (and motor when reachable)."""
        from .discovery import audio_firmware_running, find_kinect
        from .transport import UsbTransport

        unit = find_kinect(index)
        cam = UsbTransport(unit.camera, f"Kinect {unit.model.name} camera", unit.model.camera_alt_setting)
        motor = None
        try:
            if unit.model.motor_path == "motor-device" and unit.motor is not None:
                motor = Motor1414(UsbTransport(unit.motor, "Kinect motor"))
            elif unit.audio is not None:
                motor = MotorAudio(UsbTransport(unit.audio, "Kinect audio"), audio_firmware_running(unit.audio))
        except (MotorUnavailable, KinectError):
            motor = None   # streams do not need the motor
        serial = ""
        try:
            serial = unit.camera.serial_number or ""
            if set(serial) <= {"0"} and unit.audio is not None:   # 1473/K4W report zeros
                serial = unit.audio.serial_number or serial
        except Exception:
            pass
        return cls(cam, unit.model, motor, serial, "usb", **kw)

    # -- registration -------------------------------------------------------------------
    def read_registration(self) -> dict:
        """pad info, zero plane, registration info (for 640x480 video) and const shift -> meta blocks."""
        pad = parse_pad_info(self.proto.algorithm_params(0x41))
        fixed = self.proto.fixed_params()
        if len(fixed) != self.model.zero_plane_reply_bytes:
            raise KinectError(f"GET_FIXED_PARAMS returned {len(fixed)} bytes, model {self.model.name} "
                              f"sends {self.model.zero_plane_reply_bytes}")
        zp = parse_zero_plane(fixed)
        reg = parse_reg_info(self.proto.algorithm_params(0x40, 1, 30))
        shift = parse_const_shift(self.proto.algorithm_params(0x00))
        return registration_meta(reg, pad, zp, shift)

    def device_block(self) -> dict:
        return {"kind": "kinect-v1", "model": self.model.name, "serial": self.serial, "source": self.source}

    # -- controls -----------------------------------------------------------------------
    def set_ir_brightness(self, level: int) -> None:
        set_ir_brightness(self.proto, level)

    def set_color_auto(self, auto_exposure: bool | None = None, auto_white_balance: bool | None = None) -> int:
        return set_color_auto(self.proto, auto_exposure, auto_white_balance)

    def lock_exposure(self) -> dict:
        return lock_exposure(self.proto)

    # -- streams ------------------------------------------------------------------------
    def start(self, streams: tuple[str, ...], on_frame: Callable[[AssembledFrame], None]) -> None:
        """Start ``streams`` (depth and at most one of ir / rgb)."""
        video = [s for s in streams if s in ("ir", "rgb")]
        if len(video) > 1 or set(streams) - set(MODES):
            raise ValueError(f"start: streams {streams} must be depth plus at most one of ir/rgb "
                             "(IR and RGB share the video endpoint)")
        self._on_frame = on_frame
        for s in sorted(streams, key=lambda s: s != "depth"):
            self._start_mode(MODES[s])

    def _start_mode(self, mode: StreamMode) -> None:
        ep = mode.endpoint
        asm = FrameAssembler(mode, self._deliver)
        with self._lock:
            self.assemblers[ep], self.modes[ep] = asm, mode
        if ep not in self._iso:
            # transfers first, registers second, so the first frame's packets are caught
            self._iso[ep] = self.camera.start_iso(ep, self._packets_handler(ep), self._ended_handler(ep),
                                                  self.n_transfers, self.ppt)
        start_stream(self.proto, mode)

    def _packets_handler(self, ep: int):
        def on_packets(pkts):
            asm = self.assemblers.get(ep)
            if asm is not None:
                asm.feed_many(pkts)
        return on_packets

    def _ended_handler(self, ep: int):
        def on_end(err):
            if err is None:
                return
            with self._lock:
                first = self.error is None
                if first:
                    self.error = err
            asm = self.assemblers.get(ep)
            if asm is not None:
                asm.flush()
            if first and self.on_error is not None:
                self.on_error(err)
        return on_end

    def _deliver(self, frame: AssembledFrame) -> None:
        if self._on_frame is not None:
            self._on_frame(frame)

    def switch_video(self, to: str) -> None:
        """IR <-> RGB on the video endpoint while depth keeps running."""
        if to not in ("ir", "rgb"):
            raise ValueError(f"switch_video: expected 'ir' or 'rgb', got {to!r}")
        old = self.modes.get(EP_VIDEO)
        if old is not None:
            stop_stream(self.proto, old.stream)
            self.assemblers[EP_VIDEO].flush()
        self._start_mode(MODES[to])

    @property
    def streams(self) -> tuple[str, ...]:
        return tuple(m.stream for m in self.modes.values())

    def stop(self) -> None:
        """Stream registers off (if the device is still there), transfers cancelled, partial frames flushed."""
        for ep in (EP_VIDEO, EP_DEPTH):
            mode = self.modes.get(ep)
            if mode is not None and self.error is None:
                try:
                    stop_stream(self.proto, mode.stream)
                except (DeviceGone, KinectError):
                    pass
            h = self._iso.pop(ep, None)
            if h is not None:
                h.stop()
            asm = self.assemblers.pop(ep, None)
            if asm is not None:
                asm.flush()
                self.final_stats[asm.mode.stream] = vars(asm.stats).copy()
            self.modes.pop(ep, None)

    def close(self) -> None:
        self.stop()
        self.camera.close()
        if self.motor is not None:
            self.motor.t.close()

    def stats(self) -> dict[str, dict]:
        """Assembler counters per stream (running streams, else their final values)."""
        out = dict(self.final_stats)
        out.update({asm.mode.stream: vars(asm.stats).copy() for asm in self.assemblers.values()})
        return out
