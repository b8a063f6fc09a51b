"""What differs between the Kinect v1 models 1414, 1473 and 1517 (K4W), protocol doc 1.2-1.5."""
from __future__ import annotations

from dataclasses import dataclass

from .errors import UnknownModelError
from .ids import BCD_1414, PID_CAMERA, PID_CAMERA_K4W, PID_KINECT_V2, VID_MICROSOFT


@dataclass(frozen=True)
class KinectModel:
    """Per-model facts the driver acts on.

    motor_path: "motor-device" (0x02B0, control transfers) or "audio" (bulk commands on the
    audio device, only once its firmware runs).
    """

    name: str
    camera_pid: int
    camera_alt_setting: int
    zero_plane_reply_bytes: int
    motor_path: str
    keepalive_led: bool
    near_mode: bool


MODEL_1414 = KinectModel("1414", PID_CAMERA, 0, 322, "motor-device", False, False)
MODEL_1473 = KinectModel("1473", PID_CAMERA, 0, 334, "audio", True, False)
MODEL_1517 = KinectModel("1517", PID_CAMERA_K4W, 1, 334, "audio", True, True)
MODELS = {m.name: m for m in (MODEL_1414, MODEL_1473, MODEL_1517)}


def identify_model(vid: int, pid: int, bcd_device: int) -> KinectModel:
    """The model of a camera from its descriptor IDs; anything else is refused with its IDs."""
    if vid == VID_MICROSOFT and pid == PID_CAMERA:
        return MODEL_1414 if bcd_device == BCD_1414 else MODEL_1473
    if vid == VID_MICROSOFT and pid == PID_CAMERA_K4W:
        return MODEL_1517
    if vid == VID_MICROSOFT and pid == PID_KINECT_V2:
        raise UnknownModelError(vid, pid, bcd_device, "this is a Kinect v2, which speaks another protocol")
    raise UnknownModelError(vid, pid, bcd_device, "not a Kinect v1 camera (expected 045e:02ae or 045e:02bf)")
