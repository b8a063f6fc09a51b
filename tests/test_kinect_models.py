"""Model identification, sibling grouping, error messages and the shipped udev rule."""
from __future__ import annotations

import errno
import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from appfusion.core.kinect import ids
from appfusion.core.kinect.discovery import find_kinects, group_devices
from appfusion.core.kinect.errors import DeviceBusy, DeviceGone, KinectPermissionError, UnknownModelError
from appfusion.core.kinect.models import identify_model
from appfusion.core.kinect.transport import map_usb_error

REPO = Path(__file__).resolve().parents[1]


def usbdev(pid, bus=1, ports=(1, 2), bcd=0x010B):
    return SimpleNamespace(idVendor=ids.VID_MICROSOFT, idProduct=pid, bcdDevice=bcd, bus=bus, port_numbers=ports)


def test_identify_models():
    m = identify_model(0x045E, 0x02AE, 0x010B)
    assert (m.name, m.zero_plane_reply_bytes, m.camera_alt_setting, m.motor_path) == ("1414", 322, 0, "motor-device")
    m = identify_model(0x045E, 0x02AE, 0x0200)
    assert (m.name, m.zero_plane_reply_bytes, m.motor_path) == ("1473", 334, "audio")
    m = identify_model(0x045E, 0x02BF, 0x0100)
    assert (m.name, m.camera_alt_setting, m.near_mode) == ("1517", 1, True)


@pytest.mark.parametrize("vid,pid,words", [(0x045E, 0x02D9, "045e:02d9.*Kinect v2"),
                                           (0x1234, 0x02AE, "1234:02ae bcdDevice 0x010b")])
def test_unknown_models_are_refused_with_their_ids(vid, pid, words):
    with pytest.raises(UnknownModelError, match=words):
        identify_model(vid, pid, 0x010B)


def test_grouping_two_kinects_by_hub():
    devs = [usbdev(0x02AE, 1, (1, 2)), usbdev(0x02B0, 1, (1, 1)), usbdev(0x02AD, 1, (1, 3)),
            usbdev(0x02AE, 1, (4, 2)), usbdev(0x02B0, 1, (4, 1)), usbdev(0x02AD, 1, (4, 3)),
            SimpleNamespace(idVendor=0x046D, idProduct=0xC52B, bcdDevice=0, bus=1, port_numbers=(5,))]
    units = group_devices(devs)
    assert len(units) == 2
    for u, hub in zip(units, (1, 4)):
        assert u.model.name == "1414"
        assert u.motor.port_numbers[0] == hub and u.audio.port_numbers[0] == hub


def test_grouping_1473_has_no_motor_device():
    units = group_devices([usbdev(0x02AE, 2, (1, 1), bcd=0x0200), usbdev(0x02AD, 2, (1, 2)),
                           usbdev(0x02C2, 2, (1,))])
    assert units[0].model.name == "1473" and units[0].motor is None and units[0].audio.idProduct == 0x02AD


def test_lone_kinect_v2_is_named():
    with pytest.raises(UnknownModelError, match="02d9"):
        group_devices([usbdev(0x02D9)])


def test_find_kinects_on_this_machine_does_not_fail():
    assert isinstance(find_kinects(), list)       # normally none plugged into a CI box


def test_permission_error_names_the_udev_rule():
    e = map_usb_error(SimpleNamespace(errno=errno.EACCES, backend_error_code=-3), "opening Kinect 1414 camera")
    assert isinstance(e, KinectPermissionError)
    assert "docs/udev/51-appfusion-kinect.rules" in str(e) and "/etc/udev/rules.d" in str(e)
    assert isinstance(map_usb_error(SimpleNamespace(errno=None, backend_error_code=-4), "x"), DeviceGone)
    assert isinstance(map_usb_error(SimpleNamespace(errno=errno.EBUSY, backend_error_code=None), "x"), DeviceBusy)


def test_udev_rule_covers_every_pid():
    text = (REPO / "docs/udev/51-appfusion-kinect.rules").read_text()
    rules = re.findall(r'ATTR\{idVendor\}=="045e", ATTR\{idProduct\}=="([0-9a-f]{4})"', text)
    assert sorted(int(p, 16) for p in rules) == sorted(set(ids.ALL_PIDS))
