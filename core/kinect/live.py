"""The live Kinect as a FrameSource: every frame is recorded before the pipeline sees it.

Stream thread: assembled frame -> depth/IR pairing (a depth and an IR frame with device
timestamps within half a frame get the same ``t``, as the recording format requires) ->
:class:`~.recorder.Recorder` (bounded queue, never blocks). Writer thread: decode, PNG,
frames.jsonl line, then into :meth:`LiveSource.frames`. A disconnect ends ``frames()`` with
a :class:`~.errors.DeviceGone` naming the recording, which holds every frame received.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path
from typing import Iterator

from ..frames import Frame
from .assembler import AssembledFrame
from .decode import bayer_from_bytes, unpack_depth11, unpack_ir10
from .device import KinectDevice
from .errors import DeviceGone, KinectError
from .recorder import PendingFrame, Recorder

DECODERS = {"depth": unpack_depth11, "ir": unpack_ir10, "rgb": bayer_from_bytes}
HALF_FRAME_TICKS = 1_000_000     # half of 1/30 s on the ~60 MHz device clock


class _Pairer:
    """Holds at most one frame per stream until its depth/IR mate arrives."""

    def __init__(self, emit):
        self.emit = emit
        self.pending: dict[str, AssembledFrame] = {}

    def add(self, fr: AssembledFrame, paired: bool) -> None:
        if not paired or fr.stream not in ("depth", "ir"):
            self.flush()
            self.emit([fr])
            return
        other = "ir" if fr.stream == "depth" else "depth"
        mate = self.pending.pop(other, None)
        if mate is not None and abs(((fr.device_ts - mate.device_ts + 2**31) % 2**32) - 2**31) <= HALF_FRAME_TICKS:
            self.emit([mate, fr])
            return
        if mate is not None:
            self.emit([mate])
        old = self.pending.pop(fr.stream, None)
        if old is not None:
            self.emit([old])
        self.pending[fr.stream] = fr

    def flush(self) -> None:
        for fr in sorted(self.pending.values(), key=lambda f: f.host_time):
            self.emit([fr])
        self.pending.clear()


class LiveSource:
    """Record a live (or emulated) Kinect to ``out`` and serve its frames.

    meta: recording.json dict (default: the device's registration over the format defaults).
    phase: the phase new frames belong to (set ``.phase`` as the scan proceeds).
    """

    def __init__(self, device: KinectDevice, out: str | Path, meta: dict | None = None,
                 phase: str = "geometry", overwrite: bool = False, queue_size: int = 64,
                 memory_frames: int = 256, motor_poll_s: float = 0.1):
        from ..recording.writer import RecordingWriter

        self.device = device
        self.meta = meta if meta is not None else recording_meta(device)
        self.path = Path(out)
        self.phase = phase
        self.writer = RecordingWriter(self.path, self.meta, overwrite=overwrite)
        self.recorder = Recorder(self.writer, self._written, queue_size, on_error=self._device_error)
        self._pairer = _Pairer(self._submit)
        self._out: deque = deque()
        self._memory_frames = memory_frames
        self._cv = threading.Condition()
        self._t0: float | None = None
        self._last_t = 0.0
        self._done = False
        self._accel: list[float] | None = None
        self._motor_poll_s = motor_poll_s
        self._motor_thread: threading.Thread | None = None
        self.extra: dict = {}       # fields added to every frame line (e.g. the locked exposure)
        device.on_error = self._device_error

    # -- control --------------------------------------------------------------------------
    def start(self, streams: tuple[str, ...] = ("depth", "ir")) -> None:
        self._t0 = time.monotonic() if self._t0 is None else self._t0
        if self.device.motor is not None and self._motor_thread is None:
            self._read_accel()       # so that the first frame already carries gravity
            self._motor_thread = threading.Thread(target=self._poll_motor, daemon=True, name="kinect-accel")
            self._motor_thread.start()
        self.device.start(streams, self._on_frame)

    def switch_video(self, to: str) -> None:
        self._pairer.flush()
        self.device.switch_video(to)

    def stop(self) -> None:
        """Stop streaming, write everything queued, close the recording."""
        if self.device.error is None:
            self.device.stop()
        self._finish()

    # -- stream thread --------------------------------------------------------------------
    def _on_frame(self, fr: AssembledFrame) -> None:
        streams = self.device.streams
        self._pairer.add(fr, "depth" in streams and "ir" in streams)

    def _submit(self, frames: list[AssembledFrame]) -> None:
        t = max(min(f.host_time for f in frames) - (self._t0 or 0.0), self._last_t)
        self._last_t = t
        for fr in frames:
            extra = {"device_ts": fr.device_ts, **self.extra}
            if fr.lost_packets or fr.short_packets:
                extra.update(dropped_packets=fr.lost_packets, damaged=True)
                if fr.short_packets:
                    extra["short_packets"] = fr.short_packets
            if fr.frames_dropped_before:
                extra["frames_dropped_before"] = fr.frames_dropped_before
            if self._accel is not None:
                extra["accel_m_s2"] = self._accel
            self.recorder.submit(PendingFrame(fr.stream, self.phase, round(t, 6), fr.data, DECODERS[fr.stream], extra))

    def _read_accel(self) -> None:
        try:
            self._accel = [round(float(v), 4) for v in self.device.motor.read_state().accel_m_s2]
        except KinectError:
            pass   # a missed reading keeps the previous one

    def _poll_motor(self) -> None:
        while not self._done:
            time.sleep(self._motor_poll_s)
            self._read_accel()

    def _device_error(self, err: Exception) -> None:
        # The device is gone (or the disk failed): write what can be, then let frames() raise.
        threading.Thread(target=self._finish, daemon=True, name="kinect-finish").start()

    def _finish(self) -> None:
        with self._cv:
            if self._done:
                return
        self._pairer.flush()
        self.recorder.close()
        self.device.stop()
        with self._cv:
            self._done = True
            self._cv.notify_all()

    # -- writer thread --------------------------------------------------------------------
    def _written(self, frame: Frame) -> None:
        with self._cv:
            self._out.append(frame)
            if len(self._out) > self._memory_frames:
                # the consumer is behind: keep only where the frame is on disk
                k = len(self._out) - self._memory_frames - 1
                f = self._out[k]
                if isinstance(f, Frame):
                    self._out[k] = (f.i, f.t, f.phase, f.stream, f.extra)
            self._cv.notify_all()

    # -- FrameSource ----------------------------------------------------------------------
    def frames(self, phase: str | None = None, streams: tuple[str, ...] | None = None,
               start: int = 0, timeout_s: float | None = None) -> Iterator[Frame]:
        """Frames as they reach disk, until :meth:`stop`; after a disconnect, every frame that was
        recorded and then DeviceGone. ``timeout_s``: give up waiting for a frame after this long."""
        while True:
            with self._cv:
                if not self._out and not self._done:
                    self._cv.wait(timeout_s)
                    if not self._out and not self._done:
                        return
                if not self._out:
                    break
                item = self._out.popleft()
            fr = item if isinstance(item, Frame) else self._reload(item)
            if fr.i < start or (phase and fr.phase != phase) or (streams and fr.stream not in streams):
                continue
            yield fr
        werr = self.recorder.error
        if werr is not None:
            raise OSError(f"writing the recording failed: {werr}. Capture stopped; {self.path} is a valid "
                          f"recording of the {self.recorder.stats.written} frames written before that. "
                          "Free disk space (or choose another data folder) and start a new capture") from werr
        err = self.device.error
        if err is not None:
            raise DeviceGone(f"the Kinect stream ended: {err}. {self.path} is a valid recording of the "
                             f"{self.recorder.stats.written} frames received before that") from err

    def _reload(self, rec: tuple) -> Frame:
        import cv2

        from ..recording.validate import frame_file_name

        i, t, phase, stream, extra = rec
        img = cv2.imread(str(self.path / frame_file_name(stream, i)), cv2.IMREAD_UNCHANGED)
        return Frame(i, t, phase, stream, img, extra)


def recording_meta(device: KinectDevice, phases: list[dict] | None = None) -> dict:
    """recording.json for a capture: the format defaults overlaid with the device's own registration."""
    from ..recording.writer import default_meta

    reg = device.read_registration()
    d2d = reg["depth"]["disparity_to_depth"]
    meta = default_meta(device=device.device_block(), disparity_a=d2d["a"], disparity_b=d2d["b"],
                        depth_K=reg["depth"]["K"], ir_K=reg["ir"]["K"], rgb_K=reg["rgb"]["K"],
                        T_depth_rgb=reg["rgb"]["T_depth_rgb"], phases=phases)
    meta["kinect_registration"] = reg["kinect_registration"]
    return meta
