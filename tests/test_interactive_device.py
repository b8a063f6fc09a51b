"""The live device through the tick loop (Kinect emulator): frames are recorded and fused as
they arrive; unplugging mid-stage ends the stage with a message, leaves a valid recording
and a checkpoint, and the stage resumes on a reconnected device."""
import time

import numpy as np
import pytest

pytest.importorskip("bpy")

from appfusion.appfusion_addon.playback import FeedSource  # noqa: E402
from appfusion.core.kinect.device import KinectDevice  # noqa: E402
from appfusion.core.kinect.emulator import EmulatedKinect, Faults  # noqa: E402
from appfusion.core.kinect.live import LiveSource  # noqa: E402
from appfusion.core.kinect.modes import MODES  # noqa: E402
from appfusion.core.recording.validate import validate_recording  # noqa: E402
from appfusion.core.session import Session  # noqa: E402
from test_interactive_support import blob_geometry, fusing_stage  # noqa: E402


def _device(n_frames: int, disconnect_after: int | None, speed=None):
    def feed(stream):
        size = MODES[stream].frame_bytes
        return lambda k: np.random.default_rng(k).bytes(size) if k < n_frames else None

    emu = EmulatedKinect({"depth": feed("depth"), "ir": feed("ir")}, speed=speed,
                         faults=Faults(disconnect_after_frames=disconnect_after))
    return emu, KinectDevice(emu.transport(), "1414", source="emulator")


def _live_session(tmp_path, dev, name):
    live_src = LiveSource(dev, tmp_path / name, phase="geometry")
    sess = Session(FeedSource(live_src, rate=None), workdir=tmp_path / "s.session",
                   implementations={"reflectance": fusing_stage(unit_s=0.001, every=4)})
    sess.results["geometry"] = blob_geometry()
    sess.done.append("geometry")
    return sess, live_src


def _tick_until_done(runner, scene, limit_s=60.0):
    t_end = time.perf_counter() + limit_s
    while runner.tick(scene, 0.02):
        assert time.perf_counter() < t_end
        time.sleep(0.002)


def test_unplug_mid_stage_then_resume(empty_scene, tmp_path):
    from appfusion.appfusion_addon import runner

    emu, dev = _device(10_000, disconnect_after=60)
    sess, live_src = _live_session(tmp_path, dev, "capture-001.afrec")
    live = runner.attach(empty_scene, sess)
    try:
        runner.start_stage(empty_scene, "reflectance")      # starts the device's depth+IR streams
        _tick_until_done(runner, empty_scene)
    finally:
        emu.close()
    props = empty_scene.appfusion
    assert props.stage("reflectance").state == "FAILED" and props.active_stage == ""
    err = runner.last_error(empty_scene)
    assert "DeviceGone" in err and "valid recording" in err
    assert validate_recording(tmp_path / "capture-001.afrec") == []
    assert live_src.recorder.stats.written >= 60 and live_src.recorder.stats.dropped == 0
    ckpt = tmp_path / "s.session" / "state" / "reflectance.checkpoint.npz"
    assert ckpt.is_file()
    assert sess.can_start("reflectance") == (True, "")

    # reconnect: a new capture; the stage resumes from its checkpoint
    emu2, dev2 = _device(60, disconnect_after=None)
    live_src2 = LiveSource(dev2, tmp_path / "capture-002.afrec", phase="geometry")
    live.feed = sess.source = FeedSource(live_src2, rate=None)
    try:
        runner.start_stage(empty_scene, "reflectance")
        assert emu2.exhausted["depth"].wait(30) and emu2.exhausted["ir"].wait(30)
        time.sleep(0.3)
        runner.finish_capture(empty_scene)                   # the user ends the capture
        _tick_until_done(runner, empty_scene)
    finally:
        live_src2.stop()
        emu2.close()
    assert props.stage("reflectance").state == "DONE", runner.last_error(empty_scene)
    res = sess.results["reflectance"]
    assert res.first_frame > 0 and res.n_frames > 0
    runner.close(empty_scene)
