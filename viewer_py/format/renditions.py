"""Renditions: the same frames carried in more than one codec (docs/FORMAT.md 6.1).

A stream with renditions is a set of ordinary recordings, one per codec, with the same
frame indices, keyframes, quantization ranges, cameras and timestamps (only the access
units differ). The first codec is the *primary*: its file is ``NAME.t360``; every other
codec's file sits beside it as ``NAME.CODEC.t360``. Each header lists the whole set, primary
first, in ``extra.renditions`` (absent: the stream has one rendition, its own codec), so a
reader of any one file can find the others and a reader unaware of renditions reads each
file as the plain recording it is.
"""
from __future__ import annotations

import os
from pathlib import Path

from .recording import RecordingError, RecordingReader
from .records import StreamHeader

KEY = "renditions"
CODECS = ("hevc", "vp9", "av1")


def parse_codecs(text: str, allowed=CODECS) -> list[str]:
    """``"hevc,vp9"`` -> ["hevc", "vp9"]; ValueError naming the problem."""
    codecs = [c.strip().lower() for c in str(text).split(",") if c.strip()]
    if not codecs:
        raise ValueError("no codec given: use e.g. hevc, vp9 or hevc,vp9")
    for c in codecs:
        if c not in allowed:
            raise ValueError(f"unknown codec {c!r}: choose from {', '.join(allowed)} (comma-separated for renditions)")
    if len(set(codecs)) != len(codecs):
        raise ValueError(f"codec listed twice in {text!r}")
    return codecs


def header_renditions(header: StreamHeader) -> list[str]:
    """The codecs of the stream ``header`` belongs to, primary first."""
    listed = (header.extra or {}).get(KEY)
    if isinstance(listed, list) and listed and all(isinstance(c, str) for c in listed):
        return list(listed)
    return [header.codec]


def with_renditions(header: StreamHeader, codecs: list[str]) -> StreamHeader:
    """``header`` marked as one rendition of ``codecs`` (unchanged for a single codec)."""
    if len(codecs) > 1:
        header.extra = {**(header.extra or {}), KEY: list(codecs)}
    return header


def rendition_path(primary: str | os.PathLike, codec: str) -> Path:
    """The file of rendition ``codec`` beside the primary recording ``NAME.t360``."""
    p = Path(primary)
    stem = p.name[:-len(".t360")] if p.name.endswith(".t360") else p.name
    return p.with_name(f"{stem}.{codec}.t360")


def rendition_files(primary: str | os.PathLike) -> dict[str, Path]:
    """codec -> file for every rendition of the recording ``primary`` (primary first).
    RecordingError when a listed rendition's file is missing."""
    with RecordingReader(primary) as r:
        codecs = header_renditions(r.header)
        own = r.header.codec
    if codecs[0] != own:
        raise RecordingError(f"{primary}: its header lists renditions {codecs} but it holds {own}, not the "
                             f"primary {codecs[0]}; open the primary file (without .CODEC before .t360)")
    out = {own: Path(primary)}
    for c in codecs[1:]:
        p = rendition_path(primary, c)
        if not p.is_file():
            raise RecordingError(f"{primary}: rendition {c} is missing (expected {p})")
        out[c] = p
    return out


def check_aligned(readers: dict[str, RecordingReader]) -> None:
    """Refuse renditions whose frame indices or keyframes differ (RecordingError)."""
    items = list(readers.items())
    c0, r0 = items[0]
    for c, r in items[1:]:
        h0, h = r0.header, r.header
        if (h.views, h.tile_width, h.tile_height, h.fps, h.gop) != (h0.views, h0.tile_width, h0.tile_height, h0.fps, h0.gop):
            raise RecordingError(f"rendition {c} has another geometry or rate than {c0}")
        if len(r) != len(r0) or (r.index["frame_index"] != r0.index["frame_index"]).any():
            raise RecordingError(f"rendition {c} holds other frames than {c0} ({len(r)} vs {len(r0)} records)")
        if ((r.index["flags"] & 1) != (r0.index["flags"] & 1)).any():
            raise RecordingError(f"rendition {c} has keyframes at other frames than {c0}")
