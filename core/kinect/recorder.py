"""Raw frames to disk first: a writer thread fed by a bounded queue.

The stream thread calls :meth:`Recorder.submit`, which never blocks: when the queue is full
(the disk fell behind) the frame is counted as dropped, and the next frame accepted on that
stream carries ``dropped_frames_before`` in its frames.jsonl line. Only after a frame's PNG
and line are on disk is it handed to ``on_written`` (the pipeline), so whatever the pipeline
sees is already recorded. The first failed write (a full or vanished disk) stops the
recorder: nothing more is appended, ``on_error`` is told, and the recording stays valid.
"""
from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..frames import Frame


@dataclass
class PendingFrame:
    """A frame waiting to be written. ``decode`` turns ``payload`` into the image array
    (done on the writer thread, off the stream thread)."""

    stream: str
    phase: str
    t: float
    payload: object
    decode: Callable[[object], np.ndarray] | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class RecorderStats:
    submitted: int = 0
    written: int = 0
    dropped: int = 0          # queue full: never written
    failed: int = 0           # writing raised (the error is kept in Recorder.error)


_STOP = object()


class Recorder:
    """Owns a RecordingWriter on its own thread."""

    def __init__(self, writer, on_written: Callable[[Frame], None] | None = None, queue_size: int = 64,
                 on_error: Callable[[Exception], None] | None = None):
        self.writer = writer
        self.on_written = on_written
        self.on_error = on_error
        self.stats = RecorderStats()
        self.error: Exception | None = None
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._dropped_since: dict[str, int] = {}
        self._carried: dict[str, int] = {}     # drops the dropped frames themselves announced
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="kinect-recorder", daemon=True)
        self._thread.start()

    def submit(self, item: PendingFrame) -> bool:
        """Queue a frame; False (and counted) when the queue is full or the recorder closed."""
        with self._lock:
            self.stats.submitted += 1
            if not self._closed:
                n = self._dropped_since.get(item.stream, 0)
                try:
                    self._q.put_nowait(item)
                except queue.Full:
                    pass
                else:
                    if n:   # the first frame accepted after a gap says how many are missing
                        item.extra["dropped_frames_before"] = item.extra.get("dropped_frames_before", 0) + n
                        del self._dropped_since[item.stream]
                    carried = self._carried.pop(item.stream, 0)
                    if carried:
                        item.extra["frames_dropped_before"] = item.extra.get("frames_dropped_before", 0) + carried
                    return True
            self.stats.dropped += 1
            self._dropped_since[item.stream] = self._dropped_since.get(item.stream, 0) + 1
            # a dropped frame's own note (frames the assembler lost before it) moves to the next
            self._carried[item.stream] = self._carried.get(item.stream, 0) + item.extra.get("frames_dropped_before", 0)
            return False

    @property
    def backlog(self) -> int:
        return self._q.qsize()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                return
            if self.error is not None:
                # after a failed write nothing more is appended, so the recording stays valid
                self.stats.dropped += 1
                continue
            try:
                image = item.decode(item.payload) if item.decode else np.asarray(item.payload)
                extra = dict(item.extra)
                i = self.writer.write_frame(item.stream, item.phase, item.t, image, **extra)
            except Exception as e:   # a full disk must not kill the stream thread
                self.stats.failed += 1
                self.error = e
                if self.on_error is not None:
                    self.on_error(e)
                continue
            self.stats.written += 1
            if self.on_written is not None:
                self.on_written(Frame(i, item.t, item.phase, item.stream, image, extra))

    def close(self, timeout_s: float = 30.0) -> RecorderStats:
        """Write what is queued, stop the thread, close the writer."""
        with self._lock:
            if self._closed:
                return self.stats
            self._closed = True
        self._q.put(_STOP)
        self._thread.join(timeout_s)
        self.writer.close()
        return self.stats
