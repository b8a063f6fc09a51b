"""Asynchronous isochronous transfers on the libusb that pyusb already loaded (ctypes).

Why not pyusb's ``read()`` on an iso endpoint: it allocates one transfer, waits for it and
frees it, so between two calls nothing is queued and the packets of those microframes are
lost for good; it also sums the packet lengths and throws away where each packet sits in
the buffer (protocol doc 4.1-4.2). Here ``n_transfers`` transfers (8-16) of
``packets_per_transfer`` slots each stay queued: each completed transfer is handed over and
resubmitted from its callback, as the libusb asynchronous API intends. Callbacks run on one
event thread (:class:`LibusbIso`), never the caller's.

The ``libusb_transfer`` layout below is the public ABI of libusb.h; the functions are fresh
ctypes function objects (``lib["name"]``) so pyusb's own prototypes stay untouched.
"""
from __future__ import annotations

import ctypes
import sys
import threading
from ctypes import POINTER, Structure, addressof, c_char_p, c_int, c_long, c_ubyte, c_uint, c_uint8, c_void_p

from .errors import DeviceGone, StreamError

TRANSFER_TYPE_ISOCHRONOUS = 1
COMPLETED, ERROR, TIMED_OUT, CANCELLED, STALL, NO_DEVICE, OVERFLOW = range(7)
LIBUSB_ERROR_NO_DEVICE = -4
LIBUSB_ERROR_NOT_FOUND = -5


class IsoPacketDescriptor(Structure):
    _fields_ = [("length", c_uint), ("actual_length", c_uint), ("status", c_int)]


class Transfer(Structure):
    pass


_FUNCTYPE = ctypes.WINFUNCTYPE if sys.platform == "win32" else ctypes.CFUNCTYPE
TransferCallback = _FUNCTYPE(None, POINTER(Transfer))
Transfer._fields_ = [
    ("dev_handle", c_void_p), ("flags", c_uint8), ("endpoint", c_ubyte), ("type", c_ubyte),
    ("timeout", c_uint), ("status", c_int), ("length", c_int), ("actual_length", c_int),
    ("callback", TransferCallback), ("user_data", c_void_p), ("buffer", c_void_p),
    ("num_iso_packets", c_int), ("iso_packet_desc", IsoPacketDescriptor * 0),
]
DESC_OFFSET = Transfer.iso_packet_desc.offset


class Timeval(Structure):
    _fields_ = [("tv_sec", c_long), ("tv_usec", c_long)]


def packet_descriptors(t: POINTER(Transfer)) -> ctypes.Array:
    """The transfer's ``num_iso_packets`` descriptors, in place."""
    n = t.contents.num_iso_packets
    return (IsoPacketDescriptor * n).from_address(addressof(t.contents) + DESC_OFFSET)


class LibusbIso:
    """libusb functions, the context and an opened device handle, plus the event thread."""

    def __init__(self, lib, ctx, handle):
        self.ctx, self.handle = ctx, handle

        def fn(name, restype, *argtypes):
            f = lib[name]
            f.restype, f.argtypes = restype, list(argtypes)
            return f

        self._alloc = fn("libusb_alloc_transfer", POINTER(Transfer), c_int)
        self._free = fn("libusb_free_transfer", None, POINTER(Transfer))
        self._submit = fn("libusb_submit_transfer", c_int, POINTER(Transfer))
        self._cancel = fn("libusb_cancel_transfer", c_int, POINTER(Transfer))
        self._events = fn("libusb_handle_events_timeout_completed", c_int, c_void_p, POINTER(Timeval),
                          POINTER(c_int))
        self._errname = fn("libusb_error_name", c_char_p, c_int)
        self._users = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @classmethod
    def from_pyusb(cls, dev) -> "LibusbIso":
        """Share pyusb's library, context and device handle (private pyusb attributes)."""
        backend = dev._ctx.backend
        if type(backend).__module__ != "usb.backend.libusb1":
            raise StreamError(f"isochronous streaming needs pyusb's libusb1 backend, not {type(backend).__module__}")
        dev._ctx.managed_open()
        return cls(backend.lib, backend.ctx, dev._ctx.handle.handle)

    def alloc(self, n_packets: int):
        t = self._alloc(n_packets)
        if not t:
            raise MemoryError(f"libusb_alloc_transfer({n_packets}) failed")
        return t

    def free(self, t) -> None:
        self._free(t)

    def submit(self, t) -> int:
        return self._submit(t)

    def cancel(self, t) -> int:
        return self._cancel(t)

    def error_name(self, rc: int) -> str:
        return (self._errname(rc) or b"?").decode()

    def retain(self) -> None:
        """A stream starts: make sure the event thread runs."""
        with self._lock:
            self._users += 1
            if self._thread is None:
                self._stop.clear()
                self._thread = threading.Thread(target=self._loop, name="kinect-usb-events", daemon=True)
                self._thread.start()

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            stop = self._users == 0 and self._thread is not None
            th, self._thread = (self._thread, None) if stop else (None, self._thread)
        if th is not None:
            self._stop.set()
            th.join(2.0)

    def close(self) -> None:
        with self._lock:
            th, self._thread = self._thread, None
        if th is not None:
            self._stop.set()
            th.join(2.0)

    def _loop(self) -> None:
        tv = Timeval(0, 100_000)
        while not self._stop.is_set():
            self._events(self.ctx, ctypes.byref(tv), None)


class IsoStream:
    """``n_transfers`` queued iso transfers on one endpoint, resubmitted from their callback."""

    def __init__(self, usb: LibusbIso, endpoint: int, on_packets, on_end, n_transfers: int = 16,
                 packets_per_transfer: int = 16, slot_bytes: int = 1920):
        if not 1 <= n_transfers <= 64 or packets_per_transfer % 8 or n_transfers * packets_per_transfer > 1000:
            raise ValueError(f"iso endpoint 0x{endpoint:02x}: {n_transfers} transfers x {packets_per_transfer} "
                             "packets (packets must be a multiple of 8, product at most 1000)")
        self.usb, self.endpoint = usb, endpoint
        self.on_packets, self.on_end = on_packets, on_end
        self.slot = slot_bytes
        self.errors = 0            # transfers that completed with an error status, resubmitted
        self._cb = TransferCallback(self._callback)   # must outlive every transfer
        self._lock = threading.Lock()
        self._stopping = False
        self._inflight = 0
        self._error: Exception | None = None
        self._ended = threading.Event()
        self._transfers, self._buffers, self._views = [], [], []
        for k in range(n_transfers):
            buf = (c_ubyte * (slot_bytes * packets_per_transfer))()
            t = usb.alloc(packets_per_transfer)
            tc = t.contents
            tc.dev_handle = usb.handle
            tc.endpoint = endpoint
            tc.type = TRANSFER_TYPE_ISOCHRONOUS
            tc.timeout = 0
            tc.buffer = addressof(buf)
            tc.length = len(buf)
            tc.num_iso_packets = packets_per_transfer
            tc.callback = self._cb
            tc.user_data = k
            for d in packet_descriptors(t):
                d.length = slot_bytes
            self._transfers.append(t)
            self._buffers.append(buf)
            self._views.append(memoryview(buf).cast("B"))
        usb.retain()
        for t in self._transfers:
            rc = usb.submit(t)
            if rc < 0:
                self._fail(StreamError(f"submitting iso transfer on endpoint 0x{endpoint:02x}: "
                                       f"{usb.error_name(rc)}") if rc != LIBUSB_ERROR_NO_DEVICE
                           else DeviceGone(f"iso endpoint 0x{endpoint:02x}: device gone"))
                break
            with self._lock:
                self._inflight += 1
        if self._error is not None:
            err = self._error
            self.stop()
            raise err

    def _callback(self, tp) -> None:
        try:
            tc = tp.contents
            k = tc.user_data or 0
            status = tc.status
            if status == COMPLETED and not self._stopping:
                view, slot = self._views[k], self.slot
                pkts = [view[i * slot:i * slot + d.actual_length]
                        for i, d in enumerate(packet_descriptors(tp)) if d.actual_length and d.status == 0]
                if pkts:
                    self.on_packets(pkts)
            elif status == NO_DEVICE:
                self._fail(DeviceGone(f"iso endpoint 0x{self.endpoint:02x}: the Kinect was disconnected"))
            elif status == CANCELLED and not self._stopping:
                self._fail(DeviceGone(f"iso endpoint 0x{self.endpoint:02x}: transfer cancelled by the system"))
            elif status != COMPLETED:
                self.errors += 1      # ERROR/TIMED_OUT/STALL/OVERFLOW: keep the stream alive
            if not self._stopping:
                rc = self.usb.submit(tp)
                if rc == 0:
                    return
                self._fail(DeviceGone(f"iso endpoint 0x{self.endpoint:02x}: resubmit failed, "
                                      f"{self.usb.error_name(rc)}"))
        except BaseException as e:   # an exception must not escape into libusb
            self._fail(StreamError(f"iso endpoint 0x{self.endpoint:02x}: packet handler failed: {e!r}"))
        self._retire()

    def _fail(self, err: Exception) -> None:
        with self._lock:
            if self._error is None:
                self._error = err
            self._stopping = True
        for t in self._transfers:
            self.usb.cancel(t)

    def _retire(self) -> None:
        with self._lock:
            self._inflight -= 1
            done = self._inflight <= 0
        if done and not self._ended.is_set():
            self._ended.set()
            self.on_end(self._error)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Cancel the queued transfers, wait for their callbacks, free them. Idempotent."""
        with self._lock:
            self._stopping = True
            idle = self._inflight <= 0
        if not self._transfers:
            return
        for t in self._transfers:
            self.usb.cancel(t)   # LIBUSB_ERROR_NOT_FOUND for ones already done: fine
        if idle and not self._ended.is_set():
            self._ended.set()
            self.on_end(self._error)
        self._ended.wait(timeout_s)
        if self._inflight <= 0:
            for t in self._transfers:
                self.usb.free(t)
        # else: libusb still owns some transfers; leaking them is safer than freeing in flight
        self._transfers = []
        self.usb.release()
