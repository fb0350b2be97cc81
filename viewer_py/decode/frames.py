"""Iterate decoded frames of a recording (or any record source)."""
from __future__ import annotations

from typing import Iterable, Iterator

from ..codec.decoder import StreamDecoder
from ..format.records import FrameRecord, StreamHeader
from ..format.recording import RecordingReader
from .reassemble import DecodedFrame, reassemble


def decode_records(header: StreamHeader, records: Iterable[FrameRecord], threads: str = "slice") -> Iterator[DecodedFrame]:
    dec = StreamDecoder(header, threads=threads)
    for rec in records:
        for planes in dec.decode(rec):
            yield reassemble(planes, header)
    for planes in dec.flush():
        yield reassemble(planes, header)


def iter_recording(path, start_frame: int | None = None, stop_frame: int | None = None,
                   threads: str = "slice") -> Iterator[DecodedFrame]:
    """Decoded frames of a recording, from ``start_frame`` (decoding starts at the keyframe
    before it; frames before it are decoded but not yielded) up to ``stop_frame`` inclusive."""
    reader = RecordingReader(path)
    try:
        first = 0
        if start_frame is not None:
            first = reader.keyframe_at_or_before(reader.position_of(start_frame))

        def records():
            for i in range(first, len(reader)):
                rec = reader[i]
                yield rec
                if stop_frame is not None and rec.frame_index >= stop_frame:
                    return

        for frame in decode_records(reader.header, records(), threads):
            if start_frame is not None and frame.frame_index < start_frame:
                continue
            yield frame
    finally:
        reader.close()


def decode_frame(path, frame_index: int) -> DecodedFrame:
    for f in iter_recording(path, frame_index, frame_index):
        if f.frame_index == frame_index:
            return f
    raise KeyError(f"{path}: frame {frame_index} not found")
