"""Finding Kinects on the bus and grouping each camera with its motor and audio siblings."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

from .errors import NoKinectFound
from .ids import AUDIO_PIDS, CAMERA_PIDS, PID_KINECT_V2, PID_MOTOR, VID_MICROSOFT
from .models import KinectModel, identify_model


@dataclass
class KinectUnit:
    """One physical Kinect: its camera and (when present) motor and audio sub-devices."""

    camera: Any
    model: KinectModel
    motor: Any = None
    audio: Any = None

    @property
    def bus_path(self) -> str:
        ports = getattr(self.camera, "port_numbers", None) or ()
        return f"bus {self.camera.bus} port {'.'.join(map(str, ports)) or '?'}"


def _parent_key(dev) -> tuple:
    """Bus and parent hub port path (the ports minus the device's own)."""
    ports = tuple(getattr(dev, "port_numbers", None) or ())
    return (dev.bus, ports[:-1])


def find_sibling(camera, candidates: list) -> Any:
    """The doc 1.3 rule: same bus and parent hub; else the only one on the bus; else the only one."""
    same_hub = [d for d in candidates if _parent_key(d) == _parent_key(camera)]
    if same_hub:
        return same_hub[0]
    same_bus = [d for d in candidates if d.bus == camera.bus]
    if len(same_bus) == 1:
        return same_bus[0]
    return candidates[0] if len(candidates) == 1 else None


def group_devices(devices: Iterable) -> list[KinectUnit]:
    """Group pyusb-like devices (idVendor, idProduct, bcdDevice, bus, port_numbers) into Kinects.

    A Microsoft camera-like device this driver does not support raises UnknownModelError.
    """
    devs = [d for d in devices if d.idVendor == VID_MICROSOFT]
    cams = [d for d in devs if d.idProduct in CAMERA_PIDS]
    if not cams:
        v2 = [d for d in devs if d.idProduct == PID_KINECT_V2]
        if v2:
            identify_model(v2[0].idVendor, v2[0].idProduct, v2[0].bcdDevice)   # raises, naming the IDs
    motors = [d for d in devs if d.idProduct == PID_MOTOR]
    audios = [d for d in devs if d.idProduct in AUDIO_PIDS]
    units = []
    for cam in sorted(cams, key=lambda d: (d.bus, tuple(getattr(d, "port_numbers", None) or ()))):
        model = identify_model(cam.idVendor, cam.idProduct, cam.bcdDevice)
        motor = find_sibling(cam, motors) if model.motor_path == "motor-device" and motors else None
        audio = find_sibling(cam, audios) if audios else None
        units.append(KinectUnit(cam, model, motor, audio))
    return units


def find_kinects(backend=None) -> list[KinectUnit]:
    """Every Kinect v1 on the system (pyusb enumeration)."""
    import usb.core

    return group_devices(usb.core.find(find_all=True, idVendor=VID_MICROSOFT, backend=backend) or [])


def find_kinect(index: int = 0, backend=None) -> KinectUnit:
    units = find_kinects(backend)
    if index >= len(units):
        raise NoKinectFound(f"Kinect #{index} not found: {len(units)} Kinect v1 camera(s) "
                            "(045e:02ae or 045e:02bf) on the USB bus. Is it plugged in and powered "
                            "(the Xbox Kinect needs its mains adapter)?")
    return units[index]


def audio_firmware_running(audio) -> bool:
    """The audio device runs its firmware once it shows two or more interfaces (doc 5.2)."""
    try:
        return audio is not None and audio.get_active_configuration().bNumInterfaces >= 2
    except Exception:
        return False

