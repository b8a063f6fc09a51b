"""The ctypes libusb transfer layer, on the real libusb that pyusb loads: structure layout,
packet extraction from completed transfers, resubmission, disconnect and stop."""
from __future__ import annotations

import ctypes

import pytest

usb1 = pytest.importorskip("usb.backend.libusb1")

from appfusion.core.kinect import iso
from appfusion.core.kinect.errors import DeviceGone
from appfusion.core.kinect.packets import MOF, make_packet


@pytest.fixture
def lib():
    be = usb1.get_backend()
    if be is None:
        pytest.skip("libusb-1.0 is not installed")
    return be.lib


class FakeUsb(iso.LibusbIso):
    """Real libusb allocation, no device: submissions and cancels are recorded."""

    def __init__(self, lib):
        super().__init__(lib, None, None)
        self.submitted, self.cancelled = [], []

    def submit(self, t):
        self.submitted.append(ctypes.addressof(t.contents))
        return 0

    def cancel(self, t):
        self.cancelled.append(ctypes.addressof(t.contents))
        return 0

    def retain(self):
        pass

    def release(self):
        pass


def test_transfer_layout_matches_libusb(lib):
    # handle, 3 bytes + pad, timeout, status, length, actual_length, callback, user_data, buffer, count
    assert iso.DESC_OFFSET == (60 if ctypes.sizeof(ctypes.c_void_p) == 8 else 40)
    theirs = usb1._libusb_transfer              # pyusb's own, field-tested description of the ABI
    for name, *_ in theirs._fields_:
        assert getattr(iso.Transfer, name).offset == getattr(theirs, name).offset, name
    u = iso.LibusbIso(lib, None, None)
    t = u.alloc(16)                              # real libusb allocation of 16 descriptors
    t.contents.num_iso_packets = 16
    for k, d in enumerate(iso.packet_descriptors(t)):
        d.length = 1920 + k
    assert [d.length for d in iso.packet_descriptors(t)][-1] == 1935
    u.free(t)


def complete(stream, k, lengths, status=iso.COMPLETED):
    """Pretend libusb finished transfer k: fill its slots and call its callback through C."""
    t = stream._transfers[k]
    view = stream._views[k]
    for i, (d, n) in enumerate(zip(iso.packet_descriptors(t), lengths)):
        d.actual_length, d.status = n, 0
        if n:
            view[i * stream.slot:i * stream.slot + n] = make_packet(0x70, MOF, i, k, bytes([i]) * (n - 12))
    t.contents.status = status
    t.contents.callback(t)


def test_completed_transfer_yields_packets_and_is_resubmitted(lib):
    usb = FakeUsb(lib)
    got, ended = [], []
    s = iso.IsoStream(usb, 0x82, lambda pk: got.append([bytes(p) for p in pk]), ended.append,
                      n_transfers=8, packets_per_transfer=8)
    assert len(usb.submitted) == 8
    complete(s, 3, [1760, 0, 1760, 1144, 0, 0, 0, 1760])
    assert [len(p) for p in got[0]] == [1760, 1760, 1144, 1760]     # empty slots skipped
    assert got[0][1][12:14] == b"\x02\x02" and got[0][3][5] == 7     # slot position preserved
    assert len(usb.submitted) == 9 and usb.submitted[-1] == ctypes.addressof(s._transfers[3].contents)
    complete(s, 4, [0] * 8, status=iso.ERROR)                           # transient error: keep going
    assert s.errors == 1 and len(usb.submitted) == 10 and not ended
    complete(s, 5, [0] * 8, status=iso.NO_DEVICE)
    assert len(usb.cancelled) == 8
    for k in range(8):
        if k != 5:
            complete(s, k, [0] * 8, status=iso.CANCELLED)
    assert len(ended) == 1 and isinstance(ended[0], DeviceGone) and "disconnected" in str(ended[0])
    s.stop()


def test_stop_cancels_and_reports_clean_end(lib):
    usb = FakeUsb(lib)
    ended = []
    s = iso.IsoStream(usb, 0x81, lambda pk: None, ended.append, n_transfers=2, packets_per_transfer=8)
    for k in range(2):
        s._stopping = True   # what stop() sets before cancelling; libusb then calls back CANCELLED
        complete(s, k, [0] * 8, status=iso.CANCELLED)
    s.stop()
    assert ended == [None]


def test_bad_shapes_rejected(lib):
    with pytest.raises(ValueError, match="multiple of 8"):
        iso.IsoStream(FakeUsb(lib), 0x82, None, None, n_transfers=16, packets_per_transfer=12)
