"""records.peek (the cheap look at a record's fixed prefix that relays and queues use) agrees
with the full parser, reads no further than the prefix, and refuses bytes that are not a
record with a typed error; frame_prefix is what renditions of one frame share."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from viewer_py.format.quantize import Ranges
from viewer_py.format.records import (
    ENVELOPE_SIZE, FORMAT_VERSION, KIND_DECODED, KIND_FRAME, KIND_HEADER, CorruptRecord, DecodedRecord, FrameRecord,
    MalformedRecord, RecordError, StreamHeader, TruncatedRecord, UnsupportedVersion, envelope, frame_prefix,
    parse_record, peek,
)
from viewer_py.transport.ws_client import RecordQueue

RANGES = Ranges((-1.0, 0.0, -1.0), (1.0, 2.0, 1.0), -7.0, -2.0)


def frame(i=5, key=True, views=2, ts=1234.5, msb=b"\x00\x00\x01msb", lsb=b"lsb-bytes") -> FrameRecord:
    cams = np.arange(9 * views, dtype=np.float32).reshape(views, 9)
    return FrameRecord(i, ts, key, RANGES, cams, msb, lsb)


@settings(max_examples=60, deadline=None)
@given(i=st.integers(0, 2**32 - 1), key=st.booleans(), views=st.integers(1, 64),
       ts=st.floats(0, 2e9, allow_nan=False), au=st.binary(max_size=40))
def test_peek_agrees_with_the_parser_on_frame_records(i, key, views, ts, au):
    data = frame(i, key, views, ts, msb=au, lsb=au[::-1]).to_bytes()
    meta = peek(data)
    rec, _ = parse_record(data)
    assert (meta.kind, meta.length) == (KIND_FRAME, len(data) - ENVELOPE_SIZE)
    assert (meta.frame_index, meta.keyframe, meta.timestamp, meta.n_views) == (
        rec.frame_index, rec.keyframe, rec.timestamp, rec.n_views)
    assert not meta.is_header


def test_peek_of_header_and_decoded_records():
    h = StreamHeader(codec="vp9", views=2, tile_width=8, tile_height=8, fps=30.0).to_bytes()
    meta = peek(h)
    assert meta.is_header and meta.kind == KIND_HEADER and meta.length == len(h) - ENVELOPE_SIZE
    assert (meta.frame_index, meta.keyframe, meta.timestamp, meta.n_views) == (None, False, None, None)
    cams = np.zeros((1, 9), np.float32)
    d = DecodedRecord(9, 2.5, True, RANGES, cams, 2, bytes([0b11]), b"\x00" * 34).to_bytes()
    meta = peek(d)
    assert (meta.kind, meta.frame_index, meta.keyframe, meta.timestamp, meta.n_views) == (KIND_DECODED, 9, True, 2.5, 1)


def test_peek_reads_only_the_prefix():
    """No CRC and no payload check: a damaged access unit still peeks (parse_record catches
    it), and the first 34 bytes of a frame record are enough."""
    data = bytearray(frame(7, False).to_bytes())
    data[-1] ^= 0xFF
    with pytest.raises(CorruptRecord):
        parse_record(bytes(data))
    assert peek(bytes(data)).frame_index == 7
    head = bytes(data[:ENVELOPE_SIZE + 18])
    assert (peek(head).frame_index, peek(head).keyframe, peek(memoryview(head)).n_views) == (7, False, 2)


@pytest.mark.parametrize("data, err, match", [
    (b"", TruncatedRecord, "envelope needs 16 bytes, got 0"),
    (b"T360H", TruncatedRecord, "got 5"),
    (frame().to_bytes()[:ENVELOPE_SIZE + 17], TruncatedRecord, "ends inside its fixed part"),
    (b"XXXX" + frame().to_bytes()[4:], CorruptRecord, "bad magic"),
    (b"\x00" * 64, CorruptRecord, "not a tele360 record"),
    (frame().to_bytes()[:5] + bytes([FORMAT_VERSION + 1]) + frame().to_bytes()[6:], UnsupportedVersion, "version 2"),
    (envelope(0x5A, b"\x00" * 40), MalformedRecord, "unknown record kind 0x5a"),
])
def test_peek_refuses_what_is_not_a_record(data, err, match):
    with pytest.raises(err, match=match):
        peek(data)
    assert issubclass(err, RecordError)


def test_frame_prefix_is_the_shared_part_of_renditions():
    a = frame(3, True, 3, msb=b"hevc-msb", lsb=b"hevc-lsb").to_bytes()
    b = frame(3, True, 3, msb=b"vp9", lsb=b"vp9-lsb-longer").to_bytes()
    assert frame_prefix(a) == frame_prefix(b) == a[ENVELOPE_SIZE:ENVELOPE_SIZE + 52 + 36 * 3]
    assert frame_prefix(a) != frame_prefix(frame(3, False, 3).to_bytes())  # the keyframe flag differs
    with pytest.raises(MalformedRecord, match="got a stream header"):
        frame_prefix(StreamHeader(codec="vp9", views=1, tile_width=8, tile_height=8, fps=30.0).to_bytes())
    with pytest.raises(TruncatedRecord, match="before its 3 cameras"):
        frame_prefix(a[:ENVELOPE_SIZE + 60])


def test_client_queue_skips_to_the_next_keyframe_by_peeking():
    """ws_client's queue (the hub's overflow rule) reads kinds and keyframe flags with peek;
    bytes that are no record pass through for the consumer's parser to report."""
    h = StreamHeader(codec="vp9", views=2, tile_width=8, tile_height=8, fps=30.0).to_bytes()
    q = RecordQueue(maxsize=2)  # (every frame has the same capture time: no time budget acts)
    for rec in [h, frame(0, True).to_bytes(), frame(1, False).to_bytes(), frame(2, False).to_bytes(),
                frame(3, False).to_bytes(), frame(4, True).to_bytes(), b"garbage"]:
        q.put(rec)
    got = list(q.q)
    assert got[0] == h
    assert [peek(d).frame_index for d in got[1:-1]] == [4]  # 0, 1, 2 dropped on overflow, 3 until the keyframe
    assert got[-1] == b"garbage" and q.stats.dropped == 4
