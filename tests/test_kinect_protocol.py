"""Camera command protocol and stream sequences against the emulator: well-formed requests,
retries where the protocol allows them, typed errors naming the command otherwise."""
from __future__ import annotations

import struct

import pytest

from appfusion.core.kinect.emulator import EmulatedKinect, Faults
from appfusion.core.kinect.errors import BadReply, RegisterError, ReplyTimeout
from appfusion.core.kinect.modes import BAYER, DEPTH_11, IR_10
from appfusion.core.kinect.protocol import CameraProtocol, build_request, parse_reply
from appfusion.core.kinect import streams


@pytest.fixture
def emu():
    e = EmulatedKinect({})
    yield e
    e.close()


def proto_for(emu, **kw):
    return CameraProtocol(emu.transport(), reply_timeout_s=0.05, **kw)


def test_request_header_layout():
    assert build_request(0x03, 7, struct.pack("<HH", 0x06, 2)) == b"GM\x02\x00\x03\x00\x07\x00\x06\x00\x02\x00"
    with pytest.raises(ValueError, match="even"):
        build_request(0x03, 0, b"\x01")


def test_parse_reply_classifies():
    ok = b"RB\x02\x00\x02\x00\x05\x00\x00\x00\x2a\x00"
    assert parse_reply(ok, 2, 5) == ("ok", b"\x00\x00\x2a\x00")
    assert parse_reply(ok, 2, 6)[0] == "stale"            # reply to an earlier attempt
    assert parse_reply(ok, 3, 5)[0] == "bad"              # wrong command echoed
    assert parse_reply(b"XX" + ok[2:], 2, 5)[0] == "bad"
    assert parse_reply(ok[:10], 2, 5)[0] == "bad"         # shorter than its length field


def test_register_round_trip_and_tags(emu):
    p = proto_for(emu)
    p.write_register(0x15, 33)
    assert p.read_register(0x15) == 33
    assert p.tag == 2 and emu.errors == []


def test_retries_through_not_ready_junk_stale_and_bad_magic(emu):
    p = proto_for(emu)
    emu.faults.not_ready_polls, emu.faults.junk_polls, emu.faults.stale_tag = 3, 2, 1
    p.write_register(0x15, 10)
    assert (p.stats.empty_polls, p.stats.junk_polls, p.stats.stale_replies) == (3, 2, 1)
    emu.faults.bad_reply_magic = 1
    p.write_register(0x15, 11)
    assert p.stats.retries == 1 and emu.registers[0x15] == 11


def test_errors_name_the_command(emu):
    p = proto_for(emu, attempts=2)
    emu.faults.bad_reply_magic = 5
    with pytest.raises(BadReply, match=r"write register 0x06 <- 2 \(command 0x03\).*magic.*after 2 attempts"):
        p.write_register(0x06, 2)
    emu.faults.bad_reply_magic, emu.faults.reply_lost = 0, 5
    with pytest.raises(ReplyTimeout, match=r"read register 0x05 \(command 0x02\): no reply"):
        p.read_register(0x05)


def test_register_write_status_is_checked():
    class Refusing:
        name = "refusing camera"
        last = None

        def control(self, bm, req, value, index, data, timeout_ms=500):
            if bm == 0x40:
                self.last = data
                return len(data)
            cmd, tag = struct.unpack_from("<HH", self.last, 4)
            return b"RB" + struct.pack("<HHHH", 1, cmd, tag, 3)

    with pytest.raises(RegisterError, match="write register 0x13 <- 1.*status 3"):
        CameraProtocol(Refusing()).write_register(0x13, 1)


def written(emu):
    return [struct.unpack("<HH", pl) for cmd, pl in emu.commands if cmd == 0x03]


def test_start_sequences_follow_protocol_doc(emu):
    p = proto_for(emu)
    streams.start_stream(p, DEPTH_11)
    assert written(emu) == [(0x105, 0), (0x06, 0), (0x12, 3), (0x13, 1), (0x14, 0x1E), (0x06, 2), (0x17, 0)]
    emu.commands.clear()
    streams.start_stream(p, IR_10)
    assert written(emu) == [(0x19, 0), (0x1A, 1), (0x1B, 0x1E), (0x105, 0), (0x05, 3), (0x48, 0)]
    emu.commands.clear()
    streams.switch_video(p, "rgb")
    assert written(emu) == [(0x05, 0), (0x0C, 0), (0x0D, 1), (0x0E, 0x1E), (0x05, 1), (0x47, 0)]
    assert emu._streaming[0x81] is BAYER and emu._streaming[0x82] is DEPTH_11 and emu.errors == []
    streams.stop_stream(p, "depth")
    assert emu.registers[0x06] == 0


def test_ir_brightness_and_exposure_lock(emu):
    p = proto_for(emu)
    streams.set_ir_brightness(p, 50)
    assert emu.registers[0x15] == 50
    with pytest.raises(ValueError, match="1..50"):
        streams.set_ir_brightness(p, 51)
    assert emu.cmos[0x0106] & (streams.FLAG_AUTO_EXPOSURE | streams.FLAG_AUTO_WHITE_BALANCE)
    locked = streams.lock_exposure(p)
    assert emu.cmos[0x0106] & (streams.FLAG_AUTO_EXPOSURE | streams.FLAG_AUTO_WHITE_BALANCE) == 0
    assert emu.cmos[0x0106] & streams.FLAG_ANTI_FLICKER        # other flags untouched
    assert locked["exposure_us"] == pytest.approx(400 * 54.21, abs=0.1)
    streams.set_color_auto(p, auto_exposure=True)
    assert emu.cmos[0x0106] & streams.FLAG_AUTO_EXPOSURE


def test_emulator_reports_a_stream_started_in_an_unset_mode(emu):
    p = proto_for(emu)
    p.write_register(0x06, 2)            # depth on without format/resolution/rate
    assert emu.errors and "0x06" in emu.errors[0] and emu._streaming[0x82] is None


from hypothesis import given, settings, strategies as st  # noqa: E402

from appfusion.core.kinect.packets import parse_header  # noqa: E402


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF))
def test_fuzz_reply_and_header_parsers(data, cmd, tag):
    status, out = parse_reply(data, cmd, tag)
    assert status in ("ok", "stale", "bad")
    if status == "ok":
        assert data[:2] == b"RB" and len(out) % 2 == 0
    h = parse_header(data)
    assert h is None or (h.kind in (1, 2, 5) and 0 <= h.seq < 256)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.binary(max_size=40), max_size=6))
def test_fuzz_random_replies_end_in_typed_errors(replies):
    class Noisy:
        name = "noisy camera"

        def control(self, bm, req, value, index, data, timeout_ms=500):
            return len(data) if bm == 0x40 else (replies.pop(0) if replies else b"")

    p = CameraProtocol(Noisy(), attempts=2, reply_timeout_s=0.005)
    try:
        p.read_register(0x05)
    except (BadReply, ReplyTimeout) as e:
        assert "read register 0x05" in str(e)
