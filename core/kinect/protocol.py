"""The camera command protocol over EP0 (protocol doc section 2).

A request is a vendor control OUT (0x40, request 0) carrying an 8-byte header ("GM", payload
length in 16-bit words, command id, tag) and its payload; the reply is fetched with control
IN (0xC0, request 0, up to 0x200 bytes) and must echo command and tag under an "RB" header.
Replies are polled: an empty read (not ready) or a 512-byte read (a USB 3 host quirk) means
read again; a reply with an older tag is a stale one and is skipped. A malformed reply costs
one attempt; every attempt uses a fresh tag, so a late reply to an earlier attempt is
recognised as stale.
"""
from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from typing import Sequence

from .errors import BadReply, RegisterError, ReplyTimeout, TransportTimeout

REQUEST_MAGIC = b"GM"
REPLY_MAGIC = b"RB"
REPLY_MAX = 0x200
REQUEST_MAX = 0x400

CMD_READ_REGISTER = 0x02
CMD_WRITE_REGISTER = 0x03
CMD_FIXED_PARAMS = 0x04
CMD_ALGORITHM_PARAMS = 0x16
CMD_CMOS = 0x95
COMMAND_NAMES = {CMD_READ_REGISTER: "read register", CMD_WRITE_REGISTER: "write register",
                 CMD_FIXED_PARAMS: "GET_FIXED_PARAMS", CMD_ALGORITHM_PARAMS: "ALGORITHM_PARAMS",
                 CMD_CMOS: "CMOS register"}


@dataclass
class ProtocolStats:
    commands: int = 0
    retries: int = 0
    stale_replies: int = 0
    empty_polls: int = 0
    junk_polls: int = 0


def build_request(cmd: int, tag: int, payload: bytes) -> bytes:
    if len(payload) % 2 or len(payload) > REQUEST_MAX - 8:
        raise ValueError(f"command 0x{cmd:02x}: payload of {len(payload)} bytes (must be even, "
                         f"at most {REQUEST_MAX - 8})")
    return REQUEST_MAGIC + struct.pack("<HHH", len(payload) // 2, cmd, tag) + payload


def parse_reply(reply: bytes, cmd: int, tag: int) -> tuple[str, bytes]:
    """Classify one IN read: ("ok", payload), ("stale", b""), or ("bad", reason)."""
    if len(reply) < 8:
        return "bad", f"reply of {len(reply)} bytes is shorter than its header"
    if reply[:2] != REPLY_MAGIC:
        return "bad", f"reply magic {reply[:2].hex()} is not 5242 ('RB')"
    words, rcmd, rtag = struct.unpack_from("<HHH", reply, 2)
    if rtag != tag:
        # 16-bit tags: a tag a little behind ours is a late reply to an earlier attempt
        return ("stale", b"") if 0 < ((tag - rtag) & 0xFFFF) < 0x8000 else ("bad", f"reply tag {rtag} is not {tag}")
    if rcmd != cmd:
        return "bad", f"reply echoes command 0x{rcmd:02x}"
    if 8 + 2 * words > len(reply):
        return "bad", f"reply header says {2 * words} payload bytes, {len(reply) - 8} came"
    return "ok", bytes(reply[8:8 + 2 * words])


class CameraProtocol:
    """Commands to the camera through a :class:`~.transport.Transport`."""

    def __init__(self, transport, attempts: int = 3, reply_timeout_s: float = 0.5,
                 poll_interval_s: float = 0.0005, first_tag: int = 0):
        self.t = transport
        self.attempts, self.reply_timeout_s, self.poll_interval_s = attempts, reply_timeout_s, poll_interval_s
        self.tag = first_tag & 0xFFFF
        self.stats = ProtocolStats()

    def command(self, cmd: int, payload: bytes | Sequence[int] = b"", what: str | None = None) -> bytes:
        """Send one command, return the reply payload. Raises a CommandError naming ``what``."""
        if not isinstance(payload, (bytes, bytearray)):
            payload = struct.pack(f"<{len(payload)}H", *payload)
        what = what or COMMAND_NAMES.get(cmd, f"command 0x{cmd:02x}")
        self.stats.commands += 1
        reason = "no reply"
        for attempt in range(self.attempts):
            if attempt:
                self.stats.retries += 1
            tag = self.tag
            self.tag = (self.tag + 1) & 0xFFFF
            self.t.control(0x40, 0, 0, 0, build_request(cmd, tag, bytes(payload)))
            status, out = self._await_reply(cmd, tag)
            if status == "ok":
                return out
            reason = out
        err = ReplyTimeout if reason == "no reply" else BadReply
        raise err(what, cmd, f"{reason} after {self.attempts} attempts")

    def _await_reply(self, cmd: int, tag: int) -> tuple[str, bytes | str]:
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            try:
                reply = self.t.control(0xC0, 0, 0, 0, REPLY_MAX, 100)
            except TransportTimeout:
                reply = b""
            if not reply:
                self.stats.empty_polls += 1
            elif len(reply) == REPLY_MAX:
                self.stats.junk_polls += 1
            else:
                status, out = parse_reply(reply, cmd, tag)
                if status != "stale":
                    return status, out
                self.stats.stale_replies += 1
            if time.monotonic() > deadline:
                return "timeout", "no reply"
            time.sleep(self.poll_interval_s)

    # -- registers ------------------------------------------------------------------------
    def read_register(self, reg: int) -> int:
        what = f"read register 0x{reg:02x}"
        out = self.command(CMD_READ_REGISTER, [reg], what)
        if len(out) < 4:
            raise BadReply(what, CMD_READ_REGISTER, f"reply payload of {len(out)} bytes, expected 4")
        return struct.unpack_from("<H", out, 2)[0]

    def write_register(self, reg: int, value: int) -> None:
        what = f"write register 0x{reg:02x} <- {value}"
        out = self.command(CMD_WRITE_REGISTER, [reg, value], what)
        if len(out) < 2:
            raise BadReply(what, CMD_WRITE_REGISTER, f"reply payload of {len(out)} bytes, expected 2")
        status = struct.unpack_from("<H", out)[0]
        if status != 0:
            raise RegisterError(what, CMD_WRITE_REGISTER, f"camera answered status {status}")

    def read_cmos(self, reg: int) -> int:
        what = f"read CMOS register 0x{reg:04x}"
        out = self.command(CMD_CMOS, [1, reg & 0x7FFF, 0], what)
        if len(out) < 6:
            raise BadReply(what, CMD_CMOS, f"reply payload of {len(out)} bytes, expected 6")
        return struct.unpack_from("<H", out, 4)[0]

    def write_cmos(self, reg: int, value: int) -> None:
        self.command(CMD_CMOS, [1, (reg & 0x7FFF) | 0x8000, value], f"write CMOS register 0x{reg:04x} <- {value}")

    def fixed_params(self) -> bytes:
        return self.command(CMD_FIXED_PARAMS, [0, 0, 0, 0, 0], "GET_FIXED_PARAMS (zero plane)")

    def algorithm_params(self, param: int, resolution: int = 1, fps: int = 30) -> bytes:
        return self.command(CMD_ALGORITHM_PARAMS, [param, 0, resolution, fps, 0],
                            f"ALGORITHM_PARAMS 0x{param:02x}")

