"""The virtual Kinect's raw device frames, played by the emulator, come out of the driver
unchanged (the emulator's content source for the session tests)."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.kinect.decode import unpack_depth11, unpack_ir10
from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import EmulatedKinect, feed_from_virtual


def test_virtual_kinect_raw_frames_through_emulator_and_driver(meshes_dir):
    session = pytest.importorskip("appfusion.core.simulate.session")
    vk = session.VirtualKinect(frames=12, mesh_dir=meshes_dir)
    feeds = feed_from_virtual(vk.raw_frames())
    assert all(feeds[s] for s in ("depth", "ir", "rgb"))
    emu = EmulatedKinect(feeds)
    dev = KinectDevice(emu.transport(), "1414", source="emulator")
    got = {"depth": [], "ir": [], "rgb": []}
    dev.start(("depth", "rgb"), lambda f: got[f.stream].append(f))
    assert emu.exhausted["rgb"].wait(30)
    dev.switch_video("ir")
    assert emu.exhausted["ir"].wait(30) and emu.exhausted["depth"].wait(30)
    dev.stop()
    emu.close()
    assert emu.errors == []
    for s in ("depth", "ir", "rgb"):
        assert [f.data for f in got[s]] == feeds[s] and not any(f.damaged for f in got[s])
    d = unpack_depth11(got["depth"][0].data)
    assert (d < 2047).mean() > 0.3                      # a scene with readings, not garbage
    assert unpack_ir10(got["ir"][0].data).max() <= 1023
