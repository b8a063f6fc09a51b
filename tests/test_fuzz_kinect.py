"""Fuzz of the packet parser and the frame assembler against a truth model.

tests/test_kinect_assembler.py already throws random packets at the assembler (no crash, no
hang) and mangles a Bayer stream (undamaged frames exact). These targets add what a scan
depends on: for depth and IR streams under loss, bursts past the resync gap, duplicates,
reordering within the reorder window and unreadable headers, every frame delivered is one
the device sent, in order, each packet slot holds either the sent bytes or the hole fill,
``lost_packets`` and ``short_packets`` account for every hole-filled slot, and dropped frames are counted
(``frames_dropped_before`` never claims more frames than the device-timestamp gap shows).
"""
from __future__ import annotations

import numpy as np
from hypothesis import given, strategies as st

from appfusion.benchmarks.fuzz_long import fuzz_settings, tried
from appfusion.core.kinect.assembler import FrameAssembler
from appfusion.core.kinect.modes import BAYER, DEPTH_11, HEADER_BYTES, IR_10
from appfusion.core.kinect.packets import EOF, KINDS, MOF, SOF, make_packet, parse_header

TICKS = 2_000_000
MODES = {"depth": DEPTH_11, "ir": IR_10, "rgb": BAYER}


def truth(mode, k: int) -> bytes:
    return np.random.default_rng([7, k]).bytes(mode.frame_bytes)


def packets(mode, n_frames: int, seq0: int) -> list[tuple[int, int, bytes]]:
    """(frame, slot, packet) of a clean stream; frame k carries device_ts (k + 1) * TICKS."""
    n, P = mode.packets_per_frame, mode.payload_bytes
    out = []
    for k in range(n_frames):
        data = truth(mode, k)
        for j in range(n):
            kind = SOF if j == 0 else EOF if j == n - 1 else MOF
            out.append((k, j, make_packet(mode.flag, kind, seq0 + k * n + j, (k + 1) * TICKS,
                                          data[j * P:(j + 1) * P])))
    return out


# One fault: (op, where in the stream as a fraction, size).
faults = st.lists(st.tuples(st.sampled_from(["drop", "burst", "dup", "late", "garbage", "short"]),
                            st.floats(0, 1, allow_nan=False), st.integers(1, 60)), max_size=12)


def apply(faults_, pk, rng):
    """Apply faults to the (frame, slot, packet) list; garbage headers lose the magic (the
    realistic case: USB's CRC rejects flipped bits, so a bad header is junk, not a near-miss)."""
    pk = list(pk)
    for op, where, size in faults_:
        if not pk:
            break
        j = min(int(where * len(pk)), len(pk) - 1)
        if op == "drop":
            del pk[j]
        elif op == "burst":
            del pk[j:j + size]
        elif op == "dup":
            pk.insert(j, pk[j])
        elif op == "late":       # a packet arrives up to 8 places after where it belongs
            item = pk.pop(j)
            pk.insert(min(j + 1 + size % 8, len(pk)), item)
        elif op == "garbage":
            k, s, p = pk[j]
            head = bytearray(rng.bytes(HEADER_BYTES))
            head[0] = ord("X")
            pk[j] = (k, s, bytes(head) + p[HEADER_BYTES:])
        else:                    # a packet cut short
            k, s, p = pk[j]
            pk[j] = (k, s, p[:max(HEADER_BYTES, len(p) - size * 20)])
    return pk


def check_frames(mode, out, n_frames: int) -> None:
    n, P = mode.packets_per_frame, mode.payload_bytes
    hole = 0xFF if mode.stream == "depth" else 0x00
    prev = 0
    for f in out:
        assert len(f.data) == mode.frame_bytes
        assert f.device_ts % TICKS == 0 and 1 <= f.device_ts // TICKS <= n_frames, f.device_ts
        k = f.device_ts // TICKS - 1
        assert f.device_ts > prev, "frames delivered out of order or twice"
        assert f.frames_dropped_before <= k - prev // TICKS, "more drops claimed than the timestamps show"
        prev = f.device_ts
        want = truth(mode, k)
        holes = short = 0
        for j in range(n):
            a, b = f.data[j * P:(j + 1) * P], want[j * P:(j + 1) * P]
            if a == b:
                continue
            if a == bytes([hole]) * len(a):
                holes += 1
                continue
            # a short packet: its head is the sent bytes, the rest hole fill
            cut = next(i for i in range(len(a)) if a[i] != b[i])
            assert a[cut:] == bytes([hole]) * (len(a) - cut), f"frame {k} slot {j} holds bytes never sent"
            short += 1
        # a packet cut to its header leaves a whole slot of fill, counted as short, not lost
        assert f.lost_packets <= holes <= f.lost_packets + f.short_packets, (f.lost_packets, holes)
        assert f.short_packets >= short
        assert f.damaged == (holes + f.short_packets > 0)


@fuzz_settings(120)
@given(st.sampled_from(["depth", "ir", "rgb"]), faults, st.integers(0, 255), st.integers(0, 2**31))
def test_fuzz_assembler_truth_model(stream, faults_, seq0, seed):
    tried("assembler_truth_model")
    mode = MODES[stream]
    n_frames = 4
    pk = apply(faults_, packets(mode, n_frames, seq0), np.random.default_rng(seed))
    out = []
    asm = FrameAssembler(mode, out.append)
    for _, _, p in pk:
        asm.feed(p)
    asm.flush()
    check_frames(mode, out, n_frames)
    st_ = asm.stats
    assert st_.frames == len(out) and st_.lost_packets == sum(f.lost_packets for f in out)
    assert st_.frames + st_.dropped_frames <= n_frames + st_.resyncs
    if not faults_:
        assert [f.device_ts for f in out] == [(k + 1) * TICKS for k in range(n_frames)]
        assert not any(f.damaged for f in out)


@fuzz_settings(80)
@given(st.integers(0, 3), st.integers(0, 10), st.integers(0, 255))
def test_fuzz_burst_past_gap_counts_the_lost_frame(frame, extra, seq0):
    """A burst longer than the resync gap (32 packets) inside a frame: that frame is dropped,
    every other frame arrives exact, and the next one says one frame was dropped before it."""
    tried("burst_past_gap")
    mode = DEPTH_11
    pk = packets(mode, 5, seq0)
    start = frame * mode.packets_per_frame + 5 + extra
    del pk[start:start + 33 + extra]
    out = []
    asm = FrameAssembler(mode, out.append)
    for _, _, p in pk:
        asm.feed(p)
    asm.flush()
    check_frames(mode, out, 5)
    assert [f.device_ts // TICKS - 1 for f in out] == [k for k in range(5) if k != frame]
    assert not any(f.damaged for f in out)
    assert [f.frames_dropped_before for f in out] == [int(f.device_ts // TICKS - 1 == frame + 1) for f in out]
    assert asm.stats.dropped_frames == 1


@fuzz_settings(300)
@given(st.binary(min_size=0, max_size=64))
def test_fuzz_parse_header_arbitrary_bytes(data):
    tried("parse_header_bytes")
    h = parse_header(data)
    if h is None:
        return
    assert len(data) >= HEADER_BYTES and data[:2] == b"RB"
    assert h.kind in KINDS and h.stream_flag == data[3] & 0xF0 and h.seq == data[5]
    assert 0 <= h.length < 65536 and 0 <= h.timestamp < 2**32


@fuzz_settings(200)
@given(st.sampled_from([0x70, 0x80]), st.sampled_from(KINDS), st.integers(-1000, 1000),
       st.integers(0, 2**40), st.binary(max_size=1908))
def test_fuzz_parse_header_round_trip(flag, kind, seq, ts, payload):
    tried("parse_header_round_trip")
    h = parse_header(make_packet(flag, kind, seq, ts, payload))
    assert (h.stream_flag, h.kind, h.seq, h.timestamp) == (flag, kind, seq & 0xFF, ts & 0xFFFFFFFF)
    assert h.length == HEADER_BYTES + len(payload)
