"""The recorder: the stream thread never blocks, a disk that falls behind costs counted
drops (noted on the next frame written), and the pipeline only sees frames already written."""
from __future__ import annotations

import threading
import time

import numpy as np

from appfusion.core.kinect.recorder import PendingFrame, Recorder


class SlowWriter:
    def __init__(self):
        self.gate = threading.Event()
        self.lines = []
        self.closed = False

    def write_frame(self, stream, phase, t, image, **extra):
        self.gate.wait(10)
        self.lines.append((stream, t, extra))
        return len(self.lines) - 1

    def close(self):
        self.closed = True


def test_full_queue_drops_are_counted_and_noted():
    w = SlowWriter()
    seen = []
    rec = Recorder(w, lambda fr: seen.append((fr.i, len(w.lines))), queue_size=4)
    t0 = time.perf_counter()
    accepted = [rec.submit(PendingFrame("depth", "geometry", k / 30, np.zeros((2, 2), np.uint16))) for k in range(20)]
    assert time.perf_counter() - t0 < 0.5            # never waits for the stalled disk
    # one item may already be on the writer thread, so 4 or 5 accepted
    assert accepted[:4] == [True] * 4 and sum(accepted) in (4, 5)
    assert rec.stats.dropped == 20 - sum(accepted)
    w.gate.set()
    time.sleep(0.2)
    rec.submit(PendingFrame("depth", "geometry", 1.0, np.zeros((2, 2), np.uint16)))
    stats = rec.close()
    assert w.closed and stats.written == sum(accepted) + 1
    assert w.lines[-1][2] == {"dropped_frames_before": stats.dropped}
    assert all(i < n for i, n in seen)               # handed on only after the writer returned


def test_decode_runs_on_the_writer_thread_and_errors_are_kept():
    class Failing(SlowWriter):
        def write_frame(self, *a, **k):
            raise OSError("disk full")

    threads = []
    rec = Recorder(Failing(), queue_size=8)
    rec.submit(PendingFrame("ir", "geometry", 0.0, b"", lambda b: threads.append(threading.current_thread().name)
                            or np.zeros((2, 2), np.uint16)))
    stats = rec.close()
    assert threads == ["kinect-recorder"] and stats.failed == 1 and "disk full" in str(rec.error)
