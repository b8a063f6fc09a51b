"""Tilt, LED and accelerometer on both motor paths, and gravity recorded with the frames."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import EmulatedKinect
from appfusion.core.kinect.errors import MotorUnavailable
from appfusion.core.kinect.live import LiveSource
from appfusion.core.kinect.modes import DEPTH_11
from appfusion.core.kinect.motor import G, Led, Motor1414, MotorAudio


def test_motor_1414_tilt_led_accel():
    emu = EmulatedKinect({})
    m = Motor1414(emu.transport("motor"))
    m.set_tilt(10)
    assert emu.tilt_half_deg == 20
    m.set_tilt(-45)                               # clamped to the motor's range
    assert emu.tilt_half_deg == -62
    m.set_tilt(10)
    m.set_led(Led.RED)
    assert emu.led == 2
    st = m.read_state()
    assert st.tilt_deg == 10 and st.status == 0
    a = st.accel_m_s2
    assert np.linalg.norm(a) == pytest.approx(G, rel=2e-3)
    assert np.degrees(np.arctan2(a[2], a[1])) == pytest.approx(10, abs=0.2)
    emu.close()


def test_motor_through_audio_device_1473():
    emu = EmulatedKinect({}, model="1473")
    with pytest.raises(MotorUnavailable, match="firmware"):
        MotorAudio(emu.transport("audio"), firmware_running=False)
    m = MotorAudio(emu.transport("audio"), firmware_running=True)
    m.set_tilt(-7.4)
    assert emu.tilt_half_deg == -14                # whole degrees on this path
    m.set_led(Led.GREEN)
    assert emu.led == 3                            # the audio device's code for green
    st = m.read_state()
    assert st.tilt_deg == -7 and np.linalg.norm(st.accel_m_s2) == pytest.approx(G, rel=2e-3)
    assert emu.errors == []
    emu.close()


def test_gravity_is_recorded_with_frames(tmp_path):
    n = 6
    emu = EmulatedKinect({"depth": lambda k: bytes(DEPTH_11.frame_bytes) if k < n else None})
    dev = KinectDevice(emu.transport(), "1414", motor=Motor1414(emu.transport("motor")), source="emulator")
    live = LiveSource(dev, tmp_path / "g.afrec", motor_poll_s=0.01)
    live.start(("depth",))
    assert emu.exhausted["depth"].wait(30)
    live.stop()
    frames = list(live.frames())
    emu.close()
    assert len(frames) == n
    for fr in frames:
        np.testing.assert_allclose(fr.extra["accel_m_s2"], [0, G, 0], atol=0.01)
