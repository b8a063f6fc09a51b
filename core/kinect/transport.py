"""The lowest layer: control, bulk and isochronous transfers on one USB device.

Everything above (protocol, streams, motor, device) talks to a :class:`Transport`. The live
driver uses :class:`UsbTransport` (pyusb for control/bulk, :mod:`.iso` for streaming); the
tests swap in the emulator's transport, and nothing else changes.
"""
from __future__ import annotations

import errno
from typing import Callable, Protocol, Sequence

from .errors import DeviceBusy, DeviceGone, KinectError, KinectPermissionError, TransportTimeout

# on_packets receives the non-empty packets of one completed transfer, in order; the buffers
# are only valid during the call. on_end is called once, with None after stop() or the error
# that ended the stream.
PacketsCallback = Callable[[Sequence[memoryview]], None]
EndCallback = Callable[[Exception | None], None]


class IsoHandle(Protocol):
    def stop(self) -> None: ...


class Transport(Protocol):
    """One opened USB device. Timeouts in milliseconds; errors are :mod:`.errors` types."""

    name: str

    def control(self, bm_request_type: int, request: int, value: int, index: int,
                data_or_length: bytes | int, timeout_ms: int = 500) -> bytes | int:
        """OUT (bit 7 clear): send bytes, return count. IN: read up to a length, return bytes."""
        ...

    def bulk_write(self, endpoint: int, data: bytes, timeout_ms: int = 250) -> int: ...

    def bulk_read(self, endpoint: int, length: int, timeout_ms: int = 250) -> bytes: ...

    def start_iso(self, endpoint: int, on_packets: PacketsCallback, on_end: EndCallback,
                  n_transfers: int = 16, packets_per_transfer: int = 16) -> IsoHandle: ...

    def close(self) -> None: ...


def map_usb_error(e: Exception, what: str) -> KinectError:
    """Turn a pyusb/libusb error into the driver's typed error (libusb codes or errno)."""
    code = getattr(e, "backend_error_code", None)
    err = getattr(e, "errno", None)
    if code == -4 or err == errno.ENODEV:
        return DeviceGone(f"{what}: the device is gone ({e})")
    if code == -7 or err == errno.ETIMEDOUT:
        return TransportTimeout(f"{what}: timed out")
    if code == -3 or err in (errno.EACCES, errno.EPERM):
        return KinectPermissionError(what)
    if code == -6 or err == errno.EBUSY:
        return DeviceBusy(f"{what}: the interface is claimed by another program "
                          "(a libfreenect tool, or a kernel driver that could not be detached)")
    return KinectError(f"{what}: {e}")


class UsbTransport:
    """A pyusb device, claimed on interface 0 (alternate setting per model)."""

    def __init__(self, dev, name: str, alt_setting: int = 0, claim: bool = True):
        import usb.util

        self.dev, self.name = dev, name
        self._claimed = False
        self._detached = False
        self._iso = None
        what = f"{name} ({dev.idVendor:04x}:{dev.idProduct:04x} bus {dev.bus} address {dev.address})"
        self._what = what
        try:
            if claim:
                try:
                    if dev.is_kernel_driver_active(0):
                        dev.detach_kernel_driver(0)
                        self._detached = True
                except NotImplementedError:
                    pass   # Windows/macOS: no kernel driver to detach
                usb.util.claim_interface(dev, 0)
                self._claimed = True
                if alt_setting:
                    dev.set_interface_altsetting(interface=0, alternate_setting=alt_setting)
        except Exception as e:  # pyusb raises USBError with errno / backend code
            raise map_usb_error(e, f"opening {what}") from e

    def control(self, bm_request_type, request, value, index, data_or_length, timeout_ms=500):
        try:
            out = self.dev.ctrl_transfer(bm_request_type, request, value, index, data_or_length, timeout_ms)
        except Exception as e:
            raise map_usb_error(e, f"control 0x{bm_request_type:02x}/0x{request:02x} on {self._what}") from e
        return out if isinstance(out, int) else bytes(out)

    def bulk_write(self, endpoint, data, timeout_ms=250):
        try:
            return self.dev.write(endpoint, data, timeout_ms)
        except Exception as e:
            raise map_usb_error(e, f"bulk write 0x{endpoint:02x} on {self._what}") from e

    def bulk_read(self, endpoint, length, timeout_ms=250):
        try:
            return bytes(self.dev.read(endpoint, length, timeout_ms))
        except Exception as e:
            raise map_usb_error(e, f"bulk read 0x{endpoint:02x} on {self._what}") from e

    def start_iso(self, endpoint, on_packets, on_end, n_transfers=16, packets_per_transfer=16):
        from .iso import IsoStream, LibusbIso

        if self._iso is None:
            self._iso = LibusbIso.from_pyusb(self.dev)
        return IsoStream(self._iso, endpoint, on_packets, on_end, n_transfers, packets_per_transfer,
                         slot_bytes=1920)

    def close(self) -> None:
        import usb.util

        try:
            if self._iso is not None:
                self._iso.close()
            if self._claimed:
                usb.util.release_interface(self.dev, 0)
            if self._detached:
                self.dev.attach_kernel_driver(0)
        except Exception:
            pass   # closing an unplugged device: nothing left to release
        finally:
            usb.util.dispose_resources(self.dev)
