"""The driver's typed errors. Each message names the device, command or file concerned."""
from __future__ import annotations

UDEV_RULE = "docs/udev/51-appfusion-kinect.rules"


class KinectError(RuntimeError):
    """Base of every error the Kinect driver raises."""


class NoKinectFound(KinectError):
    """No supported camera is on the bus."""


class UnknownModelError(KinectError):
    """A Microsoft device that looks like a Kinect but is not one this driver supports."""

    def __init__(self, vid: int, pid: int, bcd: int | None = None, why: str = ""):
        ids = f"{vid:04x}:{pid:04x}" + (f" bcdDevice 0x{bcd:04x}" if bcd is not None else "")
        super().__init__(f"unsupported device {ids}" + (f": {why}" if why else ""))
        self.vid, self.pid, self.bcd = vid, pid, bcd


class KinectPermissionError(KinectError):
    """The OS refused to open or claim the device."""

    def __init__(self, what: str):
        super().__init__(
            f"permission denied opening {what}. On Linux install the udev rule: "
            f"sudo cp {UDEV_RULE} /etc/udev/rules.d/ && sudo udevadm control --reload-rules "
            "&& sudo udevadm trigger, then re-plug the Kinect (see docs/kinect.md). "
            "On Windows bind the libusbK driver with Zadig.")


class DeviceBusy(KinectError):
    """Another program (or a kernel driver we could not detach) holds the interface."""


class DeviceGone(KinectError):
    """The device disappeared (unplugged, reset, powered off) during an operation."""


class TransportTimeout(KinectError):
    """A single USB transfer timed out (callers decide whether to retry)."""


class CommandError(KinectError):
    """A camera command failed after the retries the protocol allows.

    ``command`` is a human name like ``"write register 0x06 <- 2"``; ``cmd`` the command id.
    """

    def __init__(self, command: str, cmd: int, reason: str):
        super().__init__(f"{command} (command 0x{cmd:02x}): {reason}")
        self.command, self.cmd, self.reason = command, cmd, reason


class ReplyTimeout(CommandError):
    """No usable reply arrived in time."""


class BadReply(CommandError):
    """Replies kept coming back malformed (magic, length, command or tag wrong)."""


class RegisterError(CommandError):
    """The camera answered a register write with a non-zero status."""


class MotorUnavailable(KinectError):
    """Tilt, LED and accelerometer are not reachable on this device."""


class StreamError(KinectError):
    """A stream could not be started, or ended abnormally."""
