"""The serial frame protocol between the host and the Pi loop (specified byte by byte in docs/protocol.md).

The spec (§3.4.1) fixes the line — UART 115200 bit/s, 8 data bits, no parity, 1 stop bit — and the
payload numbers: single-precision floats, little-endian; PWM −100…100 % to the Pi, angle 0…100 %
back.  A bare stream of floats cannot be resynchronised after one lost byte, so every message is a
frame::

    0xA5 | LEN | TYPE | SEQ | PAYLOAD (LEN bytes) | CRC16 (2 bytes, little-endian)

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor; check value 0x29B1
for b"123456789") over LEN, TYPE, SEQ and PAYLOAD.  The decoder scans for 0xA5, waits for the whole
frame, checks the CRC and on any failure drops only the start byte and rescans, so a frame hidden
behind a corrupt or truncated one is still found.  Corrupt, oversized and unknown frames are
dropped and counted in :class:`DecoderStats`; nothing raises on the loop path.

The frames decoded depend only on the bytes, never on how they arrive in pieces: every decision is
taken on a complete candidate frame (LEN + 6 bytes from its start byte), so a frame nested in
another frame's payload is part of that frame whether the bytes come one at a time or all at
once.  The price is that after a corrupt start byte the frames behind it wait until the bytes its
LEN claims have arrived (at most MAX_PAYLOAD + 6 = 38 bytes, 3.3 ms of a busy 115200 bit/s line);
:meth:`FrameDecoder.flush` resolves what is pending at the end of a stream.

Link budget: 115200 bit/s 8N1 carries 11 520 byte/s, 23.04 bytes per 2 ms cycle in each direction
(the UART is full duplex).  A telemetry frame is 6 + 10 = 16 bytes (69 % of the Pi→host budget),
a reference or PWM frame 6 + 4 = 10 bytes (43 % of host→Pi).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

__all__ = [
    "SOF",
    "MAX_PAYLOAD",
    "MsgType",
    "Command",
    "Frame",
    "FrameDecoder",
    "DecoderStats",
    "ProtocolError",
    "crc16",
    "encode",
    "encode_reference",
    "encode_pwm",
    "encode_telemetry",
    "encode_param",
    "encode_heartbeat",
    "encode_command",
    "encode_fault",
    "decode_payload",
    "PAYLOAD_FORMATS",
    "LINE_BYTES_PER_S",
]

SOF = 0xA5
MAX_PAYLOAD = 32
HEADER = 4  # SOF, LEN, TYPE, SEQ
OVERHEAD = HEADER + 2
#: Bytes per second of a 115200 bit/s 8N1 line (10 bits on the wire per byte).
LINE_BYTES_PER_S = 115200 / 10


class ProtocolError(ValueError):
    """A message that cannot be encoded (the decoder never raises; it counts)."""


class MsgType(IntEnum):
    """Frame types.  Host → Pi below 0x80, Pi → host from 0x80."""

    REFERENCE = 0x01  # f32 angle reference [% of travel]
    PWM = 0x02  # f32 duty [%] (remote-I/O mode, the spec's original)
    PARAM = 0x03  # u8 field index (ThrottleParams order), f32 value [SI]
    HEARTBEAT = 0x04  # u32 sender time [ms]
    COMMAND = 0x05  # u8 Command
    TELEMETRY = 0x81  # f32 angle [%], f32 u [%], u16 status
    FAULT = 0x82  # u16 latched fault bits, u32 cycle index
    PI_HEARTBEAT = 0x84  # u32 Pi uptime [ms]


class Command(IntEnum):
    """Codes of a COMMAND frame."""

    CLEAR_FAULTS = 1  # clear the latched faults and re-arm (the explicit restart)
    STOP = 2  # coast the motor and disarm
    MODE_REMOTE_IO = 3  # host sends PWM, Pi returns the angle
    MODE_ONBOARD = 4  # Pi runs the controller on host references


#: struct format (little-endian) of each type's payload.
PAYLOAD_FORMATS: dict[int, str] = {
    MsgType.REFERENCE: "<f",
    MsgType.PWM: "<f",
    MsgType.PARAM: "<Bf",
    MsgType.HEARTBEAT: "<I",
    MsgType.COMMAND: "<B",
    MsgType.TELEMETRY: "<ffH",
    MsgType.FAULT: "<HI",
    MsgType.PI_HEARTBEAT: "<I",
}
_STRUCTS = {t: struct.Struct(f) for t, f in PAYLOAD_FORMATS.items()}


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (table-driven, MSB first)."""
    t = _TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ t[((crc >> 8) ^ b) & 0xFF]
    return crc


class Frame(NamedTuple):
    type: int
    seq: int
    payload: bytes


def encode(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One frame's bytes."""
    if not 0 <= len(payload) <= MAX_PAYLOAD:
        raise ProtocolError(f"payload must be 0…{MAX_PAYLOAD} bytes, got {len(payload)}")
    if not 0 <= int(msg_type) <= 0xFF:
        raise ProtocolError(f"message type must be one byte, got {msg_type!r}")
    body = bytes((len(payload), int(msg_type), seq & 0xFF)) + bytes(payload)
    return bytes((SOF,)) + body + crc16(body).to_bytes(2, "little")


def _pack(msg_type: MsgType, seq: int, *values: float | int) -> bytes:
    try:
        payload = _STRUCTS[msg_type].pack(*values)
    except (struct.error, OverflowError) as exc:
        raise ProtocolError(f"{msg_type.name} payload {values!r} does not fit "
                            f"{PAYLOAD_FORMATS[msg_type]!r}: {exc}") from exc
    return encode(msg_type, seq, payload)


def encode_reference(seq: int, angle_pct: float) -> bytes:
    return _pack(MsgType.REFERENCE, seq, angle_pct)


def encode_pwm(seq: int, u_pct: float) -> bytes:
    return _pack(MsgType.PWM, seq, u_pct)


def encode_param(seq: int, index: int, value: float) -> bytes:
    return _pack(MsgType.PARAM, seq, index, value)


def encode_heartbeat(seq: int, time_ms: int, pi_side: bool = False) -> bytes:
    return _pack(MsgType.PI_HEARTBEAT if pi_side else MsgType.HEARTBEAT, seq, time_ms & 0xFFFFFFFF)


def encode_command(seq: int, command: Command | int) -> bytes:
    return _pack(MsgType.COMMAND, seq, int(command))


def encode_telemetry(seq: int, angle_pct: float, u_pct: float, status: int) -> bytes:
    return _pack(MsgType.TELEMETRY, seq, angle_pct, u_pct, status & 0xFFFF)


def encode_fault(seq: int, faults: int, cycle: int) -> bytes:
    return _pack(MsgType.FAULT, seq, faults & 0xFFFF, cycle & 0xFFFFFFFF)


def decode_payload(frame: Frame) -> tuple:
    """The payload values of a known frame type (the decoder has already checked the length)."""
    return _STRUCTS[frame.type].unpack(frame.payload)


@dataclass
class DecoderStats:
    """Counters of what the decoder saw (all cumulative)."""

    frames: int = 0  # good frames of a known type with the right length
    crc_errors: int = 0  # candidate frames whose CRC failed (corrupt, or truncated and overrun)
    bad_length: int = 0  # LEN above MAX_PAYLOAD, or not the length of the type's payload
    unknown_type: int = 0
    junk_bytes: int = 0  # bytes skipped while looking for a start byte
    seq_gaps: int = 0  # frames missing between two good frames (from SEQ)
    repeated: int = 0  # good frames with the same SEQ as the one before (a retransmission)


class FrameDecoder:
    """A streaming frame decoder: ``feed(bytes)`` returns the good frames found so far.

    The concatenated output of any sequence of ``feed`` calls is the same for every way of
    cutting the same bytes into pieces (and so are the statistics).  Never raises on input; keeps
    at most one candidate frame (MAX_PAYLOAD + 6 bytes) between calls.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = DecoderStats()
        self._last_seq: int | None = None

    def feed(self, data: bytes | bytearray) -> list[Frame]:
        self._buf += data
        return self._scan(final=False)

    def flush(self) -> list[Frame]:
        """The stream has ended: a pending candidate that cannot complete is dropped like a bad
        CRC, and the frames behind it are decoded."""
        return self._scan(final=True)

    def _scan(self, final: bool) -> list[Frame]:
        buf = self._buf
        out: list[Frame] = []
        st = self.stats
        while buf:
            if buf[0] != SOF:
                i = buf.find(SOF)
                n = len(buf) if i < 0 else i
                st.junk_bytes += n
                del buf[:n]
                continue
            if len(buf) < HEADER and not final:
                break
            length = buf[1] if len(buf) > 1 else 0
            if len(buf) > 1 and length > MAX_PAYLOAD:
                st.bad_length += 1
                del buf[:1]
                continue
            total = OVERHEAD + length
            if len(buf) < total:
                if not final:
                    break  # wait for the whole candidate: decisions never depend on the pieces
                st.crc_errors += 1  # the stream ended inside it
                del buf[:1]
                continue
            msg_type = buf[2]
            body = bytes(buf[1 : HEADER + length])
            if crc16(body) != int.from_bytes(buf[HEADER + length : total], "little"):
                st.crc_errors += 1
                del buf[:1]
                continue
            seq = buf[3]
            payload = body[3:]
            del buf[:total]
            fmt = _STRUCTS.get(msg_type)
            if fmt is None:
                st.unknown_type += 1
                continue
            if fmt.size != length:
                st.bad_length += 1
                continue
            if self._last_seq is not None:
                if seq == self._last_seq:
                    st.repeated += 1
                else:
                    st.seq_gaps += (seq - self._last_seq - 1) & 0xFF
            self._last_seq = seq
            st.frames += 1
            out.append(Frame(msg_type, seq, payload))
        return out

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self._buf)
