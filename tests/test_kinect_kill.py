"""A real ``kill -9`` of a recording process loses at most the frame in flight, and the
recording reads back (issue 4 acceptance).

The child records at 7.5 fps so that its writer keeps up even on a loaded 2-core box; the
parent kills it the moment a frame enters the recorder's queue, the worst time. (When the
disk cannot keep up, frames are counted as dropped instead: test_kinect_recorder.py.)"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording

CHILD = r"""
import sys, time, numpy as np
from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import EmulatedKinect
from appfusion.core.kinect.live import LiveSource
from appfusion.core.kinect.modes import DEPTH_11
from appfusion.core.kinect import recorder

frame = lambda k: np.random.default_rng(k).bytes(DEPTH_11.frame_bytes)
emu = EmulatedKinect({"depth": frame}, speed=0.25)         # 7.5 fps, endless
live = LiveSource(KinectDevice(emu.transport(), "1414", source="emulator"), sys.argv[1])
submit = live.recorder.submit
def logged(item):
    ok = submit(item)
    print("accepted", item.extra["device_ts"], ok, flush=True)
    return ok
live.recorder.submit = logged
live.start(("depth",))
for fr in live.frames():
    pass
"""


def test_kill_9_loses_at_most_the_frame_in_flight(tmp_path):
    rec = tmp_path / "killed.afrec"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(rec)], stdout=subprocess.PIPE, text=True, env=env)
    lines = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
            if len(lines) >= 16:
                os.kill(p.pid, signal.SIGKILL)    # right after a frame was queued
                break
        out, _ = p.communicate(timeout=30)
        lines += out.splitlines()
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == -signal.SIGKILL, "the recording child died on its own"
    accepted = [int(ln.split()[1]) for ln in lines if ln.startswith("accepted") and ln.strip().endswith("True")]
    assert validate_recording(rec) == []
    src = RecordingSource(rec)
    on_disk = [e["device_ts"] for e in src.entries]
    assert on_disk == accepted[:len(on_disk)]                 # in order, nothing skipped
    assert len(accepted) - len(on_disk) <= 1                  # only the frame being written is lost
    n = sum(1 for _ in src.frames())
    assert n == len(on_disk) >= 15
    leftovers = [q.name for q in Path(rec, "depth").iterdir() if ".tmp" in q.name]
    assert len(leftovers) <= 1
