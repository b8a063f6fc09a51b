"""Issue 4 acceptance against the emulator: a 10-second depth+IR then RGB session at 30 fps,
5% packet loss, and a disconnect mid-stream. The emulator runs faster than real time."""
from __future__ import annotations

import hashlib
import threading

import numpy as np
import pytest

from appfusion.core.kinect.device import KinectDevice
from appfusion.core.kinect.emulator import TICKS_PER_FRAME, EmulatedKinect, Faults
from appfusion.core.kinect.errors import DeviceGone
from appfusion.core.kinect.live import LiveSource
from appfusion.core.kinect.modes import MODES
from appfusion.core.recording.reader import RecordingSource
from appfusion.core.recording.validate import validate_recording
from appfusion.core.kinect.decode import unpack_depth11, unpack_ir10

SEEDS = {"depth": 1, "ir": 2, "rgb": 3}


def content(stream: str, k: int) -> bytes:
    """Frame k of a stream: depth/IR as valid packed images, rgb random mosaic bytes."""
    rng = np.random.default_rng(SEEDS[stream] * 100_000 + k)
    m = MODES[stream]
    return rng.bytes(m.frame_bytes)


def feed(stream: str, n: int):
    return lambda k: content(stream, k) if k < n else None


def digest(b: bytes) -> bytes:
    return hashlib.blake2b(b, digest_size=16).digest()


def test_ten_second_session_depth_ir_then_rgb():
    n_depth, n_video = 300, 150       # 10 s of depth; video: 5 s IR, then 5 s RGB
    emu = EmulatedKinect({"depth": feed("depth", n_depth), "ir": feed("ir", n_video), "rgb": feed("rgb", n_video)})
    dev = KinectDevice(emu.transport(), "1414", source="emulator")
    got: dict[str, list] = {"depth": [], "ir": [], "rgb": []}

    def on_frame(f):
        got[f.stream].append((digest(f.data), f.device_ts, f.damaged))

    dev.start(("depth", "ir"), on_frame)
    assert emu.exhausted["ir"].wait(60)
    dev.switch_video("rgb")
    assert emu.exhausted["rgb"].wait(60) and emu.exhausted["depth"].wait(60)
    stats = dev.stats()
    dev.stop()
    emu.close()
    assert emu.errors == []
    for s, n in (("depth", n_depth), ("ir", n_video), ("rgb", n_video)):
        assert [d for d, _, _ in got[s]] == [digest(content(s, k)) for k in range(n)], s
        assert not any(bad for _, _, bad in got[s])
        ts = np.array([t for _, t, _ in got[s]], np.int64)
        assert (np.diff(ts) == TICKS_PER_FRAME).all(), s   # consecutive device frames, none skipped
    # depth and IR of one frame slot carry the same device timestamp (they are paired on it)
    assert [t for _, t, _ in got["ir"]] == [t for _, t, _ in got["depth"][:n_video]]
    assert stats["rgb"]["lost_packets"] == 0 and stats["depth"]["bad_headers"] == 0


def test_five_percent_packet_loss_keeps_streaming_and_flags_damage():
    n = 60
    emu = EmulatedKinect({"depth": feed("depth", n), "ir": feed("ir", n)},
                         faults=Faults(loss=0.05, reorder=0.01, corrupt=0.005, seed=7))
    dev = KinectDevice(emu.transport(), "1414", source="emulator")
    got = []
    dev.start(("depth", "ir"), got.append)
    assert emu.exhausted["depth"].wait(60) and emu.exhausted["ir"].wait(60)
    dev.stop()
    emu.close()
    sent = {(f.stream, f.device_ts): f for s in ("depth", "ir") for f in emu.sent[s]}
    assert len(sent) == 2 * n
    assert len(got) >= 2 * n - 2          # nothing but the odd unrecoverable frame is dropped
    n_damaged = 0
    for f in got:
        s = sent[(f.stream, f.device_ts)]
        missing = set(s.lost) | set(s.corrupted)
        assert f.lost_packets == len(missing)
        assert f.damaged == bool(missing)
        n_damaged += f.damaged
        want, P = content(f.stream, s.index), MODES[f.stream].payload_bytes
        for j in range(MODES[f.stream].packets_per_frame):
            if j not in missing:
                assert f.data[j * P:(j + 1) * P] == want[j * P:(j + 1) * P]
    assert n_damaged > 0.9 * len(got)     # 5% of ~220 packets: almost every frame has a hole


def test_disconnect_mid_stream_leaves_valid_recording(tmp_path):
    emu = EmulatedKinect({"depth": feed("depth", 10_000), "ir": feed("ir", 10_000)},
                         faults=Faults(disconnect_after_frames=40))
    dev = KinectDevice(emu.transport(), "1414", source="emulator")
    live = LiveSource(dev, tmp_path / "cut.afrec", phase="geometry")
    live.start(("depth", "ir"))
    frames = []
    with pytest.raises(DeviceGone, match="valid recording"):
        for fr in live.frames(timeout_s=30):
            frames.append(fr)
    emu.close()
    assert len(frames) >= 40 and live.recorder.stats.dropped == 0
    assert validate_recording(tmp_path / "cut.afrec") == []
    rec = RecordingSource(tmp_path / "cut.afrec")
    assert len(rec) == len(frames) == live.recorder.stats.written
    by_ts = {(f.stream, f.device_ts): f for s in ("depth", "ir") for f in emu.sent[s]}
    n_checked = 0
    for fr in rec.frames():
        s = by_ts[(fr.stream, fr.extra["device_ts"])]
        if s.complete:
            unpack = unpack_depth11 if fr.stream == "depth" else unpack_ir10
            assert np.array_equal(fr.data, unpack(content(fr.stream, s.index)))
            assert "damaged" not in fr.extra
            n_checked += 1
        else:
            assert fr.extra["damaged"] and fr.extra["dropped_packets"] > 0   # the half frame in flight
    assert n_checked == 40
    # depth and IR of a slot share t, as paired_with_depth needs
    from appfusion.core.frames import paired_with_depth
    assert len(list(paired_with_depth(iter(rec.frames())))) >= 19


def test_stall_loses_only_the_frames_sent_meanwhile():
    n = 40
    emu = EmulatedKinect({"depth": feed("depth", n)})
    dev = KinectDevice(emu.transport(), "1414", source="emulator")
    got = []

    def on_frame(f):
        got.append(f)
        if len(got) == 10:
            emu.stall(0.2)          # ~6 frames the host never sees

    dev.start(("depth",), on_frame)
    assert emu.exhausted["depth"].wait(30)
    dev.stop()
    emu.close()
    sent = emu.sent["depth"]
    assert len(sent) == n - 6 and len(got) == len(sent)
    for f, s in zip(got, sent):
        assert f.device_ts == s.device_ts and not f.damaged and f.data == content("depth", s.index)
    jumps = np.diff([f.device_ts for f in got]) // TICKS_PER_FRAME
    assert sorted(set(jumps.tolist())) == [1, 7]
