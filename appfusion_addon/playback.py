"""Frames from a reader thread, released at their recorded rate: what the modal operators consume.

:class:`FeedSource` wraps any FrameSource (a recording, the virtual Kinect, the live device).
After :meth:`FeedSource.start_phase`, the stage's first ``frames()`` call that asks for depth
becomes the *live stream*: a reader thread pulls the inner frames, waits until each one's
recorded time ``(t - t_first) / rate`` has passed since the first, and appends it to a
bounded buffer. When the buffer is full the frame, and its mates of the same ``t``, are
dropped and counted, as a sensor's frames are lost when the consumer lags. With
``rate=None`` nothing is paced or dropped: the reader waits for room (the batch path, or a
device that paces itself and records every frame anyway).

:meth:`FeedSource.ready` says whether the next frame is already buffered, so a timer tick
never waits for the sensor. Every other ``frames()`` call (a second pass, a frame count)
reads the inner source directly; for a live device, the recording it wrote once its stream
has ended (while it streams there is nothing else to read).

:meth:`FeedSource.end_stream` (a cancel) makes a consumer that is waiting for a frame raise
:class:`StreamCancelled` rather than see the end of its frames, so a stage running in a
worker thread stops at once without taking the cut-short stream for a finished capture.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterator

from ..core.frames import Frame, FrameSource

# Frames: about a second of depth+video at 30 fps (40-50 MB), so that a stage absorbs one long
# unit (a cluster refresh or a checkpoint, 0.1-0.5 s at 100k points) and catches up.
DEFAULT_CAPACITY = 64
FPS_WINDOW_S = 2.0


class StreamCancelled(BaseException):
    """The live stream was cancelled under its consumer (a BaseException, so that no stage's
    ``except Exception`` takes it for bad data)."""


@dataclass
class FeedStats:
    """Counters of the current live stream (reset by start_phase)."""

    released: int = 0           # frames put in the buffer
    dropped: int = 0            # frames lost because the buffer was full
    delivered: int = 0          # frames handed to the stage
    recent: deque = field(default_factory=lambda: deque(maxlen=256))   # monotonic times of delivered depth
    delivered_depth: int = 0
    first_depth_t: float | None = None    # monotonic time the first / last depth frame was delivered
    last_depth_t: float | None = None

    def stream_fps(self) -> float:
        """Depth frames delivered per second from the first to the last (0 before two)."""
        n = self.delivered_depth
        if n < 2 or self.first_depth_t is None:
            return 0.0
        return (n - 1) / max(self.last_depth_t - self.first_depth_t, 1e-6)

    def fps(self, now: float | None = None) -> float:
        """Depth frames delivered per second over the last FPS_WINDOW_S."""
        now = time.monotonic() if now is None else now
        ts = [t for t in self.recent if now - t <= FPS_WINDOW_S]
        if len(ts) < 2:
            return 0.0
        return (len(ts) - 1) / max(ts[-1] - ts[0], 1e-6)


class _Stream:
    """One live stream: a reader thread filling a bounded buffer, and its single consumer."""

    def __init__(self, frames: Iterator[Frame], rate: float | None, capacity: int, stats: FeedStats,
                 observer: Callable[[Frame], None] | None, stop_evt: threading.Event):
        self.rate, self.capacity, self.stats, self.observer = rate, capacity, stats, observer
        self.buf: deque[Frame] = deque()
        self.cv = threading.Condition()
        self.stop_evt = stop_evt
        self.done = False
        self.cancelled = False
        self.error: BaseException | None = None
        self._frames = frames
        self.thread = threading.Thread(target=self._read, daemon=True, name="appfusion-feed")
        self.thread.start()

    def _read(self) -> None:
        t_first = wall0 = drop_t = None
        try:
            for fr in self._frames:
                if self.stop_evt.is_set():
                    break
                if self.rate:
                    if t_first is None:
                        t_first, wall0 = fr.t, time.monotonic()
                    wait = wall0 + (fr.t - t_first) / self.rate - time.monotonic()
                    if wait > 0 and self.stop_evt.wait(wait):
                        break
                with self.cv:
                    if self.rate and (len(self.buf) >= self.capacity or fr.t == drop_t):
                        # keep depth/IR mates together: a frame's mates go with it
                        self.stats.dropped += 1
                        drop_t = fr.t
                        continue
                    while len(self.buf) >= self.capacity and not self.stop_evt.is_set():
                        self.cv.wait(0.05)
                    self.buf.append(fr)
                    self.stats.released += 1
                    self.cv.notify_all()
                if self.observer is not None:
                    self.observer(fr)
        except BaseException as e:   # noqa: BLE001 - handed to the consumer, which re-raises it
            self.error = e
        finally:
            with self.cv:
                self.done = True
                self.cv.notify_all()

    def consume(self) -> Iterator[Frame]:
        try:
            while True:
                with self.cv:
                    while not self.buf and not self.done and not self.cancelled:
                        self.cv.wait(0.1)
                    if self.cancelled:
                        raise StreamCancelled("the live stream was cancelled")
                    if self.buf:
                        fr = self.buf.popleft()
                        self.cv.notify_all()
                    elif self.error is not None:
                        raise self.error
                    else:
                        return
                self.stats.delivered += 1
                if fr.stream == "depth":
                    now = time.monotonic()
                    self.stats.recent.append(now)
                    st = self.stats
                    st.first_depth_t = now if st.first_depth_t is None else st.first_depth_t
                    st.last_depth_t, st.delivered_depth = now, st.delivered_depth + 1
                yield fr
        finally:
            self.stop()

    def ready(self) -> bool:
        with self.cv:
            return bool(self.buf) or self.done

    def stop(self, cancel: bool = False) -> None:
        """End the stream: the reader stops after its current frame. What is buffered is still
        served, unless ``cancel``: then the consumer raises StreamCancelled at its next frame."""
        self.stop_evt.set()
        with self.cv:
            self.cancelled = self.cancelled or cancel
            self.cv.notify_all()


class FeedSource:
    """A FrameSource whose live phase arrives from a reader thread (see the module docstring).

    inner: the wrapped FrameSource. rate: playback speed (1.0 = the recorded rate) or None
    for no pacing. capacity: buffer size in frames. observer: called in the reader thread
    with each released frame (must not touch bpy).
    """

    def __init__(self, inner: FrameSource, rate: float | None = 1.0, capacity: int = DEFAULT_CAPACITY):
        if rate is not None and rate <= 0:
            raise ValueError(f"FeedSource: rate={rate} must be positive (or None for no pacing)")
        if capacity < 2:
            raise ValueError(f"FeedSource: capacity={capacity} must hold at least a depth/video pair")
        self.inner = inner
        self.rate = rate
        self.capacity = capacity
        self.observer: Callable[[Frame], None] | None = None
        self.stats = FeedStats()
        self._armed: str | None = None
        self._stream: _Stream | None = None
        self._finish_evt = threading.Event()
        self._archive: FrameSource | None = None

    @property
    def meta(self) -> dict:
        return self.inner.meta

    @property
    def is_device(self) -> bool:
        """A live device (LiveSource): its frames can be read once, as they arrive."""
        return hasattr(self.inner, "recorder")

    @property
    def path(self):
        return getattr(self.inner, "path", None)

    # -- control -------------------------------------------------------------------------
    def start_phase(self, stage: str) -> None:
        """The next frames() call of ``stage`` that asks for depth becomes the live stream."""
        self.end_stream()
        self._armed = stage
        self._finish_evt = threading.Event()
        self.stats = FeedStats()

    def ready(self) -> bool:
        """True when the next frame of the live stream is buffered, or the stream has ended: a
        frames() consumer will not wait. Before the stage has asked for its frames it is True
        too (the stage must run to ask; its first frame may then take a frame period)."""
        return self._stream is None or self._stream.ready()

    def finish(self) -> None:
        """Stop capturing: the stage gets what is buffered (and what a device has recorded), then
        the end of its frames; also when the stage has not asked for them yet."""
        self._finish_evt.set()
        if self._stream is not None:
            with self._stream.cv:
                self._stream.cv.notify_all()

    def end_stream(self, join_s: float = 1.0) -> None:
        """Stop the live stream and forget it (cancel): a consumer still reading it raises
        StreamCancelled."""
        s, self._stream, self._armed = self._stream, None, None
        if s is not None:
            s.stop(cancel=True)
            s.thread.join(join_s)

    @property
    def streaming(self) -> bool:
        return self._stream is not None and not self._stream.done

    # -- FrameSource ---------------------------------------------------------------------
    def frames(self, phase: str | None = None, streams: tuple[str, ...] | None = None,
               start: int = 0) -> Iterator[Frame]:
        if self._armed is not None and phase in (self._armed, None) and (streams is None or "depth" in streams):
            self._armed = None
            # finishing a recording or the virtual Kinect stops at once (later frames are "not
            # captured yet"); finishing a device first serves what it has already recorded
            stop_evt = threading.Event() if self.is_device else self._finish_evt
            it = (self._device_frames(phase, streams, stop_evt) if self.is_device
                  else self.inner.frames(phase, streams, start))
            self._stream = _Stream(it, self.rate, self.capacity, self.stats, self.observer, stop_evt)
            return self._stream.consume()
        return self._reread(phase, streams, start)

    def _device_frames(self, phase, streams, stop_evt: threading.Event) -> Iterator[Frame]:
        """A device's frames until the capture is finished, the device stops or it is unplugged
        (DeviceGone from the LiveSource). Short waits, so that finishing never hangs on a
        sensor that has gone quiet."""
        finish = self._finish_evt
        while not (stop_evt.is_set() or finish.is_set()):
            yield from self.inner.frames(phase, streams, 0, timeout_s=0.1)
            if not self.inner.device.streams:
                break
        if not stop_evt.is_set():
            yield from self.inner.frames(phase, streams, 0, timeout_s=0.1)   # what is left, or its error

    def _reread(self, phase, streams, start) -> Iterator[Frame]:
        if not self.is_device:
            return self.inner.frames(phase, streams, start)
        if self.streaming or self._armed:
            return iter(())        # a device's frames arrive once; they are not on disk yet
        if self._archive is None:
            from ..core.recording.reader import RecordingSource

            self._archive = RecordingSource(self.inner.path)
        return self._archive.frames(phase, streams, start)

    def close(self) -> None:
        self.end_stream()
        if self.is_device:
            self.inner.stop()
