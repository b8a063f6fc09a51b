"""Packet header and frame assembly: known answers for clean, lossy, reordered, duplicated and
corrupt packet streams, and a hypothesis fuzz (no crash, no hang)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from appfusion.core.kinect.assembler import FrameAssembler
from appfusion.core.kinect.modes import BAYER, DEPTH_11, IR_10
from appfusion.core.kinect.packets import EOF, MOF, SOF, make_packet, parse_header


def frame_bytes(mode, k: int) -> bytes:
    return np.random.default_rng(1000 + k).bytes(mode.frame_bytes)


def packets_of(mode, k: int, seq0: int, ts: int | None = None) -> list[bytes]:
    data, n, P = frame_bytes(mode, k), mode.packets_per_frame, mode.payload_bytes
    ts = 2_000_000 * k if ts is None else ts
    return [make_packet(mode.flag, SOF if j == 0 else EOF if j == n - 1 else MOF, seq0 + j, ts,
                        data[j * P:(j + 1) * P]) for j in range(n)]


def stream(mode, n_frames: int, seq0: int = 250) -> list[list[bytes]]:
    n = mode.packets_per_frame
    return [packets_of(mode, k, seq0 + k * n) for k in range(n_frames)]


def collect(mode):
    out = []
    return FrameAssembler(mode, out.append), out


def test_geometry_matches_protocol_doc():
    assert (DEPTH_11.packets_per_frame, DEPTH_11.last_payload_bytes) == (242, 1132)
    assert (IR_10.packets_per_frame, IR_10.last_payload_bytes) == (205, 1168)
    assert (BAYER.packets_per_frame, BAYER.last_payload_bytes) == (162, 12)


def test_header_round_trip():
    p = make_packet(0x70, EOF, 300, 0xDEADBEEF, b"x" * 1132)
    h = parse_header(p)
    assert (h.stream_flag, h.kind, h.seq, h.length, h.timestamp) == (0x70, EOF, 300 & 0xFF, 1144, 0xDEADBEEF)
    assert p[3] == 0x75 and p[6:8] == b"\x04\x78"          # flag byte and big-endian length (doc 3.3)
    assert parse_header(b"RB" + bytes(5)) is None
    assert parse_header(b"XX" + p[2:]) is None
    assert parse_header(p[:3] + b"\x73" + p[4:]) is None   # unknown frame-position nibble


@pytest.mark.parametrize("mode", [DEPTH_11, IR_10, BAYER])
def test_clean_stream_every_frame_exact(mode):
    asm, out = collect(mode)
    for pk in stream(mode, 4):
        asm.feed_many(pk)
    assert [f.data for f in out] == [frame_bytes(mode, k) for k in range(4)]
    assert [f.device_ts for f in out] == [2_000_000 * k for k in range(4)]
    assert not any(f.damaged for f in out) and asm.stats.resyncs == 1


def test_waits_for_start_of_frame():
    asm, out = collect(DEPTH_11)
    frames = stream(DEPTH_11, 3)
    asm.feed_many(frames[0][100:])          # joined mid-frame
    asm.feed_many(frames[1] + frames[2])
    assert [f.data for f in out] == [frame_bytes(DEPTH_11, 1), frame_bytes(DEPTH_11, 2)]
    assert asm.stats.unsynced == 142


def test_lost_packets_flag_frame_and_fill_holes():
    asm, out = collect(DEPTH_11)
    frames = stream(DEPTH_11, 3)
    lost = {0, 17, 18, 241}                  # includes the SOF and the EOF of frame 1
    asm.feed_many(frames[0])
    asm.feed_many([p for j, p in enumerate(frames[1]) if j not in lost])
    asm.feed_many(frames[2])
    assert len(out) == 3
    f = out[1]
    assert f.damaged and f.lost_packets == 4 and not out[0].damaged and not out[2].damaged
    want, got, P = frame_bytes(DEPTH_11, 1), np.frombuffer(f.data, np.uint8), DEPTH_11.payload_bytes
    for j in range(242):
        seg = slice(j * P, min((j + 1) * P, DEPTH_11.frame_bytes))
        if j in lost:
            assert (got[seg] == 0xFF).all()   # holes decode to 2047 = no reading
        else:
            assert got[seg].tobytes() == want[seg]
    assert f.device_ts == 2_000_000          # last packet's timestamp when the EOF is lost


def test_reordered_packets_are_put_back():
    asm, out = collect(IR_10)
    frames = stream(IR_10, 2)
    f0 = frames[0][:]
    f0[10], f0[11] = f0[11], f0[10]
    f0[-1], f0[-2] = f0[-2], f0[-1]                     # EOF before its predecessor
    f1 = frames[1][:]
    asm.feed_many(f0[:-1])
    asm.feed_many([f1[0], f0[-1]] + f1[1:])           # a straggler after the next SOF
    assert [f.data for f in out] == [frame_bytes(IR_10, 0), frame_bytes(IR_10, 1)]
    assert asm.stats.late_filled == 2


def test_duplicates_and_corrupt_headers_are_ignored():
    asm, out = collect(BAYER)
    pk = stream(BAYER, 2)
    bad = [pk[0][5][:12], b"XX" + pk[0][6][2:], pk[0][7][:3] + b"\x71" + pk[0][7][4:], b""]
    asm.feed_many(pk[0][:8] + [pk[0][7]] + bad + pk[0][8:] + pk[1])
    assert [f.data for f in out] == [frame_bytes(BAYER, 0), frame_bytes(BAYER, 1)]
    assert asm.stats.duplicates == 2 and asm.stats.bad_headers == 3  # the bare header repeats packet 5


def test_large_gap_resyncs_at_next_frame_and_counts_the_drop():
    asm, out = collect(DEPTH_11)
    frames = stream(DEPTH_11, 4)
    asm.feed_many(frames[0] + frames[1][:50] + frames[1][150:] + frames[2] + frames[3])
    assert [f.data for f in out] == [frame_bytes(DEPTH_11, k) for k in (0, 2, 3)]
    assert out[1].frames_dropped_before == 1 and asm.stats.dropped_frames == 1


def test_sequence_numbers_wrap_and_stray_stream_flag():
    asm, out = collect(DEPTH_11)
    frames = stream(DEPTH_11, 5, seq0=255)
    video = packets_of(BAYER, 0, 0)
    asm.feed_many([p for f in frames for p in f] + video[:5])
    assert len(out) == 5 and asm.stats.bad_headers == 5


def test_flush_delivers_open_frame_flagged():
    asm, out = collect(IR_10)
    asm.feed_many(stream(IR_10, 1)[0][:-3])
    asm.flush()
    assert len(out) == 1 and out[0].lost_packets == 3


packet_lists = st.lists(st.one_of(
    st.binary(max_size=40),
    st.builds(lambda flag, kind, seq, ts, n: make_packet(flag, kind, seq, ts, b"\xAB" * n),
              st.sampled_from([0x70, 0x80, 0x00]), st.sampled_from([SOF, MOF, EOF, 3]),
              st.integers(0, 255), st.integers(0, 2**32 - 1), st.integers(0, 2000)),
), max_size=300)


@settings(max_examples=150, deadline=None)
@given(packet_lists)
def test_fuzz_random_packets_never_crash(pkts):
    for mode in (DEPTH_11, BAYER):
        asm, out = collect(mode)
        asm.feed_many(pkts)
        asm.flush()
        for f in out:
            assert len(f.data) == mode.frame_bytes and 0 <= f.lost_packets <= mode.packets_per_frame


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 161)), max_size=30), st.integers(0, 2**31))
def test_fuzz_mangled_real_stream(edits, seed):
    """Drop, duplicate, swap and corrupt packets of a clean stream: every frame delivered
    undamaged is byte-exact, nothing crashes."""
    rng = np.random.default_rng(seed)
    pk = [p for f in stream(BAYER, 3) for p in f]
    for op, j in edits:
        j %= len(pk)
        if op == 0:
            del pk[j]
        elif op == 1:
            pk.insert(j, pk[j])
        elif op == 2 and j + 1 < len(pk):
            pk[j], pk[j + 1] = pk[j + 1], pk[j]
        else:
            pk[j] = rng.bytes(12) + pk[j][12:]
    asm, out = collect(BAYER)
    asm.feed_many(pk)
    asm.flush()
    truth = {frame_bytes(BAYER, k) for k in range(3)}
    for f in out:
        if not f.damaged:
            assert f.data in truth
