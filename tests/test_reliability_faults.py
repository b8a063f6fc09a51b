"""Fault injection through the device emulator, the whole capture path running unchanged
(protocol, iso transport, assembler, pairing, recorder, writer).

Faults: packet loss up to 10 %, bursts past the resync gap, reordered and duplicated packets,
corrupted headers, stalled transfers, a disconnect and a reconnect mid-stage, a slow disk and
a failing disk. For each the capture keeps running or stops with a clear message, and:

- the recording validates and every frame it lists reads back equal to what the device sent
  (bytes of undamaged frames exact; damaged frames flagged with their lost packet count);
- no frame is lost silently: between two recorded frames of a stream, every frame the
  device clock says went by is announced in the later line (``frames_dropped_before`` from
  the assembler, ``dropped_frames_before`` from the recorder).
"""
from __future__ import annotations

import hashlib
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from appfusion.core.kinect.decode import unpack_depth11, unpack_ir10
from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import TICKS_PER_FRAME, EmulatedKinect, Faults
from appfusion.core.kinect.errors import DeviceGone
from appfusion.core.kinect.live import LiveSource
from appfusion.core.kinect.modes import MODES
from appfusion.core.kinect.packets import SOF, parse_header
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording
from appfusion.core.session import Progress, Session

UNPACK = {"depth": unpack_depth11, "ir": unpack_ir10}
ANNOUNCED = ("frames_dropped_before", "dropped_frames_before")


def content(stream: str, k: int) -> bytes:
    return np.random.default_rng([{"depth": 1, "ir": 2}[stream], k]).bytes(MODES[stream].frame_bytes)


def feed(stream: str, n: int):
    return lambda k: content(stream, k) if k < n else None


class PacketFaults:
    """A transport wrapper that mangles the packet lists the emulator hands to the host:
    bursts (consecutive packets gone), duplicates and swaps, across transfer boundaries."""

    def __init__(self, inner, burst: float = 0.0, burst_len: int = 40, dup: float = 0.0, swap: float = 0.0,
                 seed: int = 0):
        self.inner, self.burst, self.burst_len, self.dup, self.swap = inner, burst, burst_len, dup, swap
        self.rng = np.random.default_rng(seed)
        self.bursts = 0
        self.sof_delivered: set[tuple[int, int]] = set()   # (stream flag, device timestamp)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def start_iso(self, endpoint, on_packets, on_end, n_transfers=16, packets_per_transfer=16):
        left = {"burst": 0}

        def mangled(pkts):
            out = []
            for p in pkts:
                if left["burst"] > 0:
                    left["burst"] -= 1
                    continue
                if self.rng.random() < self.burst:
                    self.bursts += 1
                    left["burst"] = self.burst_len - 1
                    continue
                out.append(p)
                if self.rng.random() < self.dup:
                    out.append(p)
            for j in range(len(out) - 1):
                if self.rng.random() < self.swap:
                    out[j], out[j + 1] = out[j + 1], out[j]
            for p in out:
                h = parse_header(p)
                if h is not None and h.kind == SOF:
                    self.sof_delivered.add((h.stream_flag, h.timestamp))
            on_packets(out)
        return self.inner.start_iso(endpoint, mangled, on_end, n_transfers, packets_per_transfer)


class Capture:
    """One emulated capture into ``out``; the consumer (the pipeline) runs in the test thread."""

    def __init__(self, out: Path, n: int = 40, faults: Faults | None = None, wrap=None, speed=None,
                 write_delay_s: float = 0.0, fail_after: int | None = None, queue_size: int = 64,
                 on_feed=None):
        def fed(stream):
            f = feed(stream, n)
            return f if on_feed is None else (lambda k: (on_feed(self, stream, k), f(k))[1])
        self.emu = EmulatedKinect({"depth": fed("depth"), "ir": fed("ir")}, faults=faults, speed=speed)
        t = self.emu.transport()
        self.transport = wrap(t) if wrap else t
        self.dev = KinectDevice(self.transport, "1414", source="emulator")
        self.live = LiveSource(self.dev, out, queue_size=queue_size)
        w = self.live.writer
        real = w.write_frame
        self.writes = 0

        def write(*a, **k):
            self.writes += 1
            if fail_after is not None and self.writes > fail_after:
                raise OSError(28, "No space left on device")
            if write_delay_s:
                time.sleep(write_delay_s)
            return real(*a, **k)
        w.write_frame = write
        self.seen = []
        self.error: Exception | None = None

    def run(self, timeout_s: float = 60, during=None) -> "Capture":
        def stopper():
            for s in ("depth", "ir"):
                self.emu.exhausted[s].wait(timeout_s)
            time.sleep(0.3)
            self.live.stop()
        threading.Thread(target=stopper, daemon=True).start()
        self.live.start(("depth", "ir"))
        try:
            for fr in self.live.frames(timeout_s=timeout_s):
                self.seen.append(fr)
                if during is not None:
                    during(self, fr)
        except (DeviceGone, OSError) as e:
            self.error = e
        self.emu.close()
        return self


def _sof_reached(cap: Capture, stream: str, f) -> bool:
    """Whether frame ``f``'s start-of-frame packet reached the host intact."""
    if 0 in f.lost or 0 in f.corrupted:
        return False
    delivered = getattr(cap.transport, "sof_delivered", None)
    return delivered is None or (MODES[stream].flag, f.device_ts) in delivered


def check_recording(cap: Capture, exact_damage: bool = True) -> dict:
    """The recording validates, reads back equal to what was sent, and accounts for every
    frame sent; returns counts for the report."""
    path = cap.live.path
    assert validate_recording(path) == []
    rec = RecordingSource(path)
    sent = {(s, f.device_ts): f for s in ("depth", "ir") for f in cap.emu.sent[s]}
    n_exact = n_damaged = 0
    for fr in rec.frames():
        s = sent[(fr.stream, fr.extra["device_ts"])]
        if fr.extra.get("damaged"):
            n_damaged += 1
            assert fr.extra["dropped_packets"] > 0 or fr.extra.get("short_packets", 0) > 0
            if exact_damage:
                assert fr.extra["dropped_packets"] == len(set(s.lost) | set(s.corrupted)), fr.i
        else:
            assert s.complete and not (s.lost or s.corrupted)
            assert np.array_equal(fr.data, UNPACK[fr.stream](content(fr.stream, s.index))), fr.i
            n_exact += 1
    # Everything the pipeline saw is on disk, and in the same order.
    assert [f.i for f in cap.seen] == [e["i"] for e in rec.entries][:len(cap.seen)]
    unannounced = 0
    for stream in ("depth", "ir"):
        sent_ts = sorted(f.device_ts for f in cap.emu.sent[stream])
        lines = [e for e in rec.entries if e["stream"] == stream]
        rec_ts = [e["device_ts"] for e in lines]
        assert rec_ts == sorted(rec_ts) and len(set(rec_ts)) == len(rec_ts)
        # Before the first start-of-frame is caught nothing is synced, so those frames cannot be
        # announced: the host may join mid-frame (1), and every frame whose start-of-frame packet
        # never reached it is lost unsynced. Frames the recorder's queue dropped before its first
        # line (a slow start under load) are announced on that line.
        first_ts = rec_ts[0] if rec_ts else float("inf")
        lead = [f for f in cap.emu.sent[stream] if f.device_ts < first_ts]
        unsynced = sum(not _sof_reached(cap, stream, f) for f in lead)
        announced_first = sum(lines[0].get(k, 0) for k in ANNOUNCED) if lines else 0
        assert len(lead) <= 1 + unsynced + announced_first, \
            f"{stream}: {len(lead)} frames before the first recorded one, {unsynced} of them unsynced"
        for a, b, line in zip(rec_ts, rec_ts[1:], lines[1:]):
            # by the device clock: frames the host missed during a stall were never 'sent' to it
            missing = round((b - a) / TICKS_PER_FRAME) - 1
            assert missing >= sum(a < t < b for t in sent_ts)
            announced = sum(line.get(k, 0) for k in ANNOUNCED)
            assert announced <= missing, f"{stream} i={line['i']}: announces {announced}, {missing} missing"
            unannounced += missing - announced
    assert unannounced == 0, f"{unannounced} frames lost without a note in frames.jsonl"
    return {"frames": len(rec), "exact": n_exact, "damaged": n_damaged}


@pytest.mark.parametrize("faults", [
    Faults(loss=0.10, seed=1),
    Faults(loss=0.03, reorder=0.05, corrupt=0.01, seed=2),
    Faults(corrupt=0.05, seed=3),
], ids=["loss10", "loss-reorder-corrupt", "corrupt5"])
def test_packet_faults_keep_recording_and_flag_damage(tmp_path, faults):
    cap = Capture(tmp_path / "c.afrec", n=30, faults=faults).run()
    assert cap.error is None and cap.emu.errors == []
    got = check_recording(cap)
    assert got["damaged"] > 0 and got["frames"] >= 30


def test_bursts_duplicates_and_swaps(tmp_path):
    wrap = lambda t: PacketFaults(t, burst=0.002, burst_len=40, dup=0.02, swap=0.02, seed=5)   # noqa: E731
    cap = Capture(tmp_path / "c.afrec", n=40, wrap=wrap).run()
    assert cap.error is None and cap.transport.bursts > 0
    stats = cap.dev.stats()
    assert stats["depth"]["duplicates"] + stats["ir"]["duplicates"] > 0
    assert stats["depth"]["resyncs"] + stats["ir"]["resyncs"] > 2          # bursts past the gap resync
    check_recording(cap, exact_damage=False)


def test_stalled_transfers_lose_only_what_was_sent_meanwhile(tmp_path):
    def on_feed(cap, stream, k):
        if stream == "depth" and k == 10:
            cap.emu.stall(0.2)           # the host misses ~6 frames of both streams
    cap = Capture(tmp_path / "c.afrec", n=40, on_feed=on_feed).run()
    assert cap.error is None
    got = check_recording(cap)
    assert got["damaged"] == 0 and got["frames"] >= 2 * (40 - 7) - 2
    gaps = np.diff([e["device_ts"] for e in RecordingSource(cap.live.path).entries if e["stream"] == "depth"])
    assert gaps.max() > 2 * gaps.min()           # the stall shows in device_ts


def test_slow_disk_drops_are_counted_and_recording_intact(tmp_path):
    cap = Capture(tmp_path / "c.afrec", n=40, write_delay_s=0.02, queue_size=4).run()
    assert cap.error is None and cap.live.recorder.stats.dropped > 0
    got = check_recording(cap)
    assert got["frames"] == cap.live.recorder.stats.written


def test_slow_disk_and_packet_loss_together_announce_everything(tmp_path):
    """A frame the assembler announced drops before, then dropped by a full queue, must pass
    its note on: otherwise frames vanish from the count."""
    wrap = lambda t: PacketFaults(t, burst=0.003, burst_len=40, seed=9)   # noqa: E731
    cap = Capture(tmp_path / "c.afrec", n=40, wrap=wrap, write_delay_s=0.02, queue_size=3).run()
    assert cap.live.recorder.stats.dropped > 0
    check_recording(cap, exact_damage=False)


def test_failing_disk_stops_with_a_clear_message(tmp_path):
    cap = Capture(tmp_path / "c.afrec", n=200, fail_after=12, speed=0.5).run(timeout_s=20)
    assert isinstance(cap.error, OSError), cap.error
    msg = str(cap.error)
    assert "No space left" in msg and str(cap.live.path) in msg and "12 frames" in msg
    assert len(cap.seen) == 12
    assert validate_recording(cap.live.path) == []
    assert len(RecordingSource(cap.live.path)) == 12


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_disconnect_and_reconnect_mid_stage(tmp_path):
    """A stage consumes the live source; the Kinect is unplugged mid-stage. The stage stops
    with DeviceGone naming the recording and keeps its checkpoint; after reconnecting into a
    new capture the stage resumes from the checkpoint. The first capture is untouched."""
    totals = []

    def counting_stage(ctx):
        ck = ctx.checkpoint or {"n": 0}
        n = int(ck["n"])
        for _ in ctx.source.frames(timeout_s=30):
            n += 1
            ctx.save_checkpoint({"n": n})
            yield Progress("geometry", 0.5, f"{n} frames")
        totals.append(n)
        return None

    work = tmp_path / "session"
    cap1 = Capture(work / "capture-001.afrec", n=10_000, faults=Faults(disconnect_after_frames=30))
    sess = Session(cap1.live, workdir=work, implementations={"geometry": counting_stage})
    cap1.live.start(("depth", "ir"))
    with pytest.raises(DeviceGone, match="valid recording"):
        for _ in sess.run_stage("geometry"):
            pass
    cap1.emu.close()
    sess.cancel()
    first = RecordingSource(cap1.live.path)
    n1 = len(first)
    assert validate_recording(cap1.live.path) == [] and n1 >= 30
    ck = sess._ctx.checkpoint
    assert ck["n"] == n1            # every recorded frame reached the stage before the error
    before = _digest(cap1.live.path)

    cap2 = Capture(work / "capture-002.afrec", n=20)
    sess.source = cap2.live
    threading.Thread(target=lambda: (cap2.emu.exhausted["depth"].wait(30), cap2.emu.exhausted["ir"].wait(30),
                                     time.sleep(0.3), cap2.live.stop()), daemon=True).start()
    cap2.live.start(("depth", "ir"))
    for _ in sess.run_stage("geometry"):
        pass
    cap2.emu.close()
    assert "geometry" in sess.done
    assert validate_recording(cap2.live.path) == [] and _digest(cap1.live.path) == before
    n2 = len(RecordingSource(cap2.live.path))
    assert n2 >= 38
    assert totals == [n1 + n2]       # resumed from its checkpoint: both captures counted once
