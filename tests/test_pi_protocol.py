"""The serial frame protocol: CRC against references, round trips, and fuzzing of the decoder."""

import binascii
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deploy_pi import protocol as P

#: hypothesis examples per fuzz property; `python -m benchmarks.bench_fuzz` runs 10⁶ seeded inputs
FUZZ_EXAMPLES = 2_000


def test_crc16_matches_the_catalogue_check_value_and_binascii():
    # CRC-16/CCITT-FALSE check value from the CRC catalogue (Greg Cook's "reveng" list).
    assert P.crc16(b"123456789") == 0x29B1
    data = bytes(range(256)) * 3
    assert P.crc16(data) == binascii.crc_hqx(data, 0xFFFF)


def test_frame_bytes_are_as_documented():
    f = P.encode_pwm(7, -12.5)
    assert f[0] == 0xA5 and f[1] == 4 and f[2] == 0x02 and f[3] == 7
    assert struct.unpack("<f", f[4:8])[0] == -12.5  # little-endian float32 (spec §3.4.1)
    assert int.from_bytes(f[8:10], "little") == binascii.crc_hqx(f[1:8], 0xFFFF)
    assert len(P.encode_telemetry(0, 50.0, 10.0, 3)) == 16


def test_round_trip_of_every_type():
    frames = [P.encode_reference(1, 42.0), P.encode_pwm(2, -100.0), P.encode_param(3, 4, 0.25),
              P.encode_heartbeat(4, 123456), P.encode_command(5, P.Command.CLEAR_FAULTS),
              P.encode_telemetry(6, 99.5, -3.25, 0x8001), P.encode_fault(7, 0x21, 99999),
              P.encode_heartbeat(8, 5, pi_side=True)]
    dec = P.FrameDecoder()
    out = dec.feed(b"".join(frames))
    assert [f.seq for f in out] == [1, 2, 3, 4, 5, 6, 7, 8]
    assert P.decode_payload(out[2]) == (4, 0.25)
    assert P.decode_payload(out[5]) == (99.5, -3.25, 0x8001)
    assert P.decode_payload(out[6]) == (0x21, 99999)
    assert dec.stats.frames == 8 and dec.stats.crc_errors == 0 and dec.pending == 0


def test_byte_by_byte_feeding_and_sequence_gaps():
    dec = P.FrameDecoder()
    stream = P.encode_reference(0, 1.0) + P.encode_reference(1, 2.0) + P.encode_reference(5, 3.0)
    out = []
    for b in stream:
        out += dec.feed(bytes([b]))
    assert [P.decode_payload(f)[0] for f in out] == [1.0, 2.0, 3.0]
    assert dec.stats.seq_gaps == 3


def test_corrupt_truncated_and_unknown_frames_are_dropped_and_counted():
    good = P.encode_reference(9, 33.0)
    corrupt = bytearray(P.encode_pwm(1, 5.0))
    corrupt[5] ^= 0x10
    truncated = P.encode_pwm(2, 6.0)[:7]
    unknown = P.encode(0x42, 3, b"\x01\x02")
    wrong_len = P.encode(P.MsgType.PWM, 4, b"\x00\x00")
    dec = P.FrameDecoder()
    out = dec.feed(bytes(corrupt) + truncated + unknown + wrong_len + good)
    assert out == [P.Frame(P.MsgType.REFERENCE, 9, good[4:8])]
    assert dec.stats.crc_errors >= 2 and dec.stats.unknown_type == 1 and dec.stats.bad_length == 1


def test_encoding_errors_are_clear():
    with pytest.raises(P.ProtocolError, match="payload must be"):
        P.encode(1, 0, bytes(40))
    with pytest.raises(P.ProtocolError, match="does not fit"):
        P.encode_param(0, 300, 1.0)


@settings(max_examples=FUZZ_EXAMPLES, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200), st.lists(st.integers(0, 255), max_size=4))
def test_decoder_survives_random_bytes(data, cuts):
    """Random byte strings, fed in random pieces, never raise and leave a bounded buffer."""
    dec = P.FrameDecoder()
    pieces, start = [], 0
    for c in sorted(cuts):
        pieces.append(data[start:c])
        start = c
    pieces.append(data[start:])
    for piece in pieces:
        for f in dec.feed(piece):
            assert f.type in P.PAYLOAD_FORMATS
            P.decode_payload(f)
    assert dec.pending <= P.MAX_PAYLOAD + 6


@settings(max_examples=500, derandomize=True, deadline=None)
@given(st.lists(st.tuples(st.binary(max_size=40), st.floats(-100, 100, width=32)), min_size=1, max_size=8))
def test_frames_are_found_behind_any_junk(items):
    """Every real frame between arbitrary junk is recovered, in order (resynchronisation)."""
    stream, sent = b"", []
    for i, (junk, value) in enumerate(items):
        stream += junk + P.encode_reference(i, value)
        sent.append((i, value))
    dec = P.FrameDecoder()
    got = [(f.seq, P.decode_payload(f)[0]) for f in dec.feed(stream) + dec.flush()
           if f.type == P.MsgType.REFERENCE]
    it = iter(got)
    assert all(any(g == s for g in it) for s in sent)  # `sent` is a subsequence of `got`


def test_a_repeated_frame_is_counted_as_repeated_not_as_255_lost():
    dec = P.FrameDecoder()
    f = P.encode_reference(7, 1.0)
    out = dec.feed(f + f + P.encode_reference(8, 2.0))
    assert len(out) == 3 and dec.stats.seq_gaps == 0 and dec.stats.repeated == 1


def test_a_frame_nested_in_a_payload_is_part_of_its_frame_however_the_bytes_come():
    inner = P.encode_reference(1, 42.0)  # 10 bytes: fits in a 32-byte payload
    outer = P.encode(0x42, 2, b"\x00" * 3 + inner + b"\x00" * 5)  # a frame of an unknown type
    stream = P.encode_reference(0, 1.0) + outer + P.encode_reference(3, 3.0)
    whole = P.FrameDecoder()
    out_whole = whole.feed(stream)
    bytewise = P.FrameDecoder()
    out_bytes = [f for b in stream for f in bytewise.feed(bytes([b]))]
    assert out_whole == out_bytes and whole.stats == bytewise.stats
    assert [f.seq for f in out_whole] == [0, 3] and whole.stats.unknown_type == 1  # inner not delivered


def _frames_and_junk():
    """Streams of good frames, frames nested in other frames' payloads, corrupt and truncated
    frames and junk (with start bytes in it)."""
    ref = st.builds(lambda s, v: P.encode_reference(s, v), st.integers(0, 255), st.floats(-1e3, 1e3, width=32))
    fault = st.builds(lambda s, b, c: P.encode_fault(s, b, c), st.integers(0, 255), st.integers(0, 0xFFFF),
                      st.integers(0, 2 ** 32 - 1))
    good = st.one_of(ref, fault)
    nested = st.builds(lambda s, pre, g, post: P.encode(0x42, s, (pre + g + post)[: P.MAX_PAYLOAD]),
                       st.integers(0, 255), st.binary(max_size=6), good, st.binary(max_size=6))
    corrupt = st.builds(lambda g, i, x: bytes(b ^ (x if k == i % len(g) else 0) for k, b in enumerate(g)),
                        good, st.integers(0, 40), st.integers(1, 255))
    truncated = st.builds(lambda g, n: g[: max(1, n % len(g))], good, st.integers(1, 40))
    junk = st.binary(max_size=12).map(lambda b: b.replace(b"\x00", bytes([P.SOF])))
    return st.lists(st.one_of(good, nested, corrupt, truncated, junk), max_size=6).map(b"".join)


@settings(max_examples=FUZZ_EXAMPLES, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(_frames_and_junk(), st.lists(st.integers(0, 400), max_size=8))
def test_the_decoded_frames_do_not_depend_on_the_chunking(stream, cuts):
    """The same bytes, fed whole, one byte at a time, or cut anywhere: the same frames, the same
    statistics (before and after the end-of-stream flush)."""
    def run(pieces):
        dec = P.FrameDecoder()
        out = [f for piece in pieces for f in dec.feed(piece)]
        return out, out + dec.flush(), dec.stats

    bounds = [0] + sorted(min(c, len(stream)) for c in cuts) + [len(stream)]
    whole = run([stream])
    assert run([stream[a:b] for a, b in zip(bounds, bounds[1:])]) == whole
    assert run([stream[i:i + 1] for i in range(len(stream))]) == whole
