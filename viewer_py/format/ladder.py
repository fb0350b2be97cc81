"""Bitrate ladders in stream headers (docs/FORMAT.md 5.3): which rungs a stream carries and
the header each rung's viewers get.

A ladder stream's header holds ``extra["ladder"]``: one entry per rung, best first, e.g.
``[{"lsb_qp": 24}, {"lsb_qp": 32}, {"lsb_qp": 44}]`` (an entry may also hold
``"bitrate"``: that rung was encoded to a target in bit/s for its two streams together, as
``tele360 encode --bitrate`` means it). Its frames are ladder records
(``records.LadderRecord``: the MSB once, one LSB access unit per rung). A viewer of rung ``r``
gets :func:`rung_header` (the same header with ``extra["rung"] = r``) and the frame records of
that rung (``records.split_ladder``): exactly what a single-rung encoder at that rung's
settings would have sent, so every existing decoder plays it. A stream without a ladder is a
ladder of one rung.

Half-resolution rungs (revision 1.3): an entry with ``"downsample": 2`` is a rung of the
Gaussian maps downsampled 2x per axis (format/downsample.py), with its own MSB; such rungs
come last, and their viewers' header has half the tile size (:func:`rung_header`).
"""
from __future__ import annotations

import dataclasses

from .records import HEADER_FIELDS, MAX_RUNGS, FrameRecord, LadderRecord, MalformedRecord, StreamHeader, check_field

MAX_LSB_QP = 51  # what the encoders take (codec/encoder.py MAX_QP)
HALF = 2  # the one downsampling a rung may declare: 2x per axis
HALF_PREFIX = "h"  # "h38" in a rung list: a half-resolution rung at LSB QP 38


class LadderError(ValueError):
    """A header's ladder description is not usable (says which entry and why)."""


def rungs_of(header: StreamHeader) -> list[dict]:
    """The rung descriptions of ``header`` (one empty entry for a stream without a ladder).
    Raises LadderError for a malformed ``extra.ladder``."""
    ladder = (header.extra or {}).get("ladder")
    if ladder is None:
        return [{}]
    if not isinstance(ladder, list) or not 1 <= len(ladder) <= MAX_RUNGS:
        raise LadderError(f"extra.ladder must be a list of 1..{MAX_RUNGS} rungs")
    for i, r in enumerate(ladder):
        if not isinstance(r, dict):
            raise LadderError(f"extra.ladder[{i}] must be an object")
        if "lsb_qp" in r:
            try:
                check_field("lsb_qp", r["lsb_qp"], HEADER_FIELDS["lsb_qp"])
            except MalformedRecord as e:
                raise LadderError(f"extra.ladder[{i}]: {e}") from None
        b = r.get("bitrate")
        if b is not None and (isinstance(b, bool) or not isinstance(b, (int, float)) or not b >= 0):
            raise LadderError(f"extra.ladder[{i}].bitrate must be a number of bit/s >= 0, got {b!r}")
        d = r.get("downsample", 1)
        if d not in (1, HALF) or isinstance(d, bool):
            raise LadderError(f"extra.ladder[{i}].downsample must be 1 or {HALF}, got {d!r}")
        if d == HALF and i == 0:
            raise LadderError("extra.ladder[0]: rung 0 is at full resolution (half-resolution rungs come last)")
        if d == 1 and i and ladder[i - 1].get("downsample", 1) == HALF:
            raise LadderError(f"extra.ladder[{i}]: a full-resolution rung after a half-resolution one "
                              "(half-resolution rungs come last)")
    return [dict(r) for r in ladder]


def half_rungs(header: StreamHeader) -> int:
    """How many rungs (the last ones) are at half resolution."""
    return sum(1 for r in rungs_of(header) if r.get("downsample", 1) == HALF)


def ladder_entries(rungs: list[tuple]) -> list[dict]:
    """``extra.ladder`` for rungs of (LSB QP, bitrate or 0[, downsample]), best first."""
    return [{"lsb_qp": int(r[0]), **({"bitrate": int(r[1])} if r[1] else {}),
             **({"downsample": int(r[2])} if len(r) > 2 and r[2] != 1 else {})} for r in rungs]


def parse_rungs(text: str) -> list[tuple[int, int]]:
    """``"24,32,44,h38"`` -> [(24, 1), (32, 1), (44, 1), (38, 2)]: (LSB QP, downsample) of
    each rung, best first; ``hQP`` is a half-resolution rung (they come last). ValueError
    naming the problem (not a number, out of range, not increasing, too many, out of order)."""
    parts = [t.strip() for t in str(text).split(",")]
    if not any(parts):
        raise ValueError("no rungs given: list LSB QPs best first, e.g. 24,32,44 (h38: a half-resolution rung)")
    out: list[tuple[int, int]] = []
    for t in parts:
        half = t.lower().startswith(HALF_PREFIX)
        try:
            q = int(t[1:] if half else t)
        except ValueError:
            raise ValueError(f"rung {t!r} is not an LSB QP (an integer 0..{MAX_LSB_QP}, or h and one for a "
                             "half-resolution rung); list QPs best first, e.g. 24,32,44,h38") from None
        if not 0 <= q <= MAX_LSB_QP:
            raise ValueError(f"rung QP {q} is outside 0..{MAX_LSB_QP}")
        d = HALF if half else 1
        if half and not out:
            raise ValueError(f"rung {t!r}: rung 0 is at full resolution (a half-resolution rung comes last)")
        if out and d < out[-1][1]:
            raise ValueError(f"rung {t!r}: a full-resolution rung after a half-resolution one (those come last)")
        if out and d == out[-1][1] and q <= out[-1][0]:
            raise ValueError(f"rungs go best first, so their QPs must increase: {t} after {out[-1][0]}")
        out.append((q, d))
    if len(out) > MAX_RUNGS:
        raise ValueError(f"{len(out)} rungs: a ladder has at most {MAX_RUNGS}")
    return out


def parse_rung_qps(text: str) -> list[int]:
    """``"24,32,44"`` -> [24, 32, 44]: the LSB QPs of a ladder of full-resolution rungs (the
    demo's), best first. ValueError as :func:`parse_rungs`, and for a half-resolution rung."""
    rungs = parse_rungs(text)
    if any(d != 1 for _, d in rungs):
        raise ValueError(f"{text}: half-resolution rungs (h...) are for tele360 encode --rungs, not here")
    return [q for q, _ in rungs]


def rung_frame(record: FrameRecord | LadderRecord, rung: int) -> FrameRecord:
    """The frame record a viewer of ``rung`` gets from a stored record (a frame record is its
    own only rung). LadderError for a rung the record does not carry."""
    n = record.n_rungs if isinstance(record, LadderRecord) else 1
    if not 0 <= rung < n:
        raise LadderError(f"frame {record.frame_index}: rung {rung} does not exist (rungs 0..{n - 1})")
    return record.rung_record(rung) if isinstance(record, LadderRecord) else record


def rung_header(header: StreamHeader, rung: int) -> StreamHeader:
    """The header a viewer of ``rung`` gets (the stream's own header for a single rung): the
    same with ``extra.rung = rung`` and ``lsb_qp`` that rung's."""
    rungs = rungs_of(header)
    if not 0 <= rung < len(rungs):
        raise LadderError(f"rung {rung} does not exist: the stream has rungs 0..{len(rungs) - 1}")
    if len(rungs) == 1 and "ladder" not in (header.extra or {}):
        return header
    qp = rungs[rung].get("lsb_qp", header.lsb_qp)
    return dataclasses.replace(header, lsb_qp=int(qp), extra={**(header.extra or {}), "rung": rung},
                               **_rung_size(header, rungs[rung]))


def _rung_size(header: StreamHeader, rung: dict) -> dict:
    """The tile size of a rung's own stream (half the header's for a half-resolution rung)
    and its codec strings (a half-resolution rung's entry declares those of its canvases)."""
    d = int(rung.get("downsample", 1))
    if d == 1:
        return {}
    cs = rung.get("codec_strings")
    return {"tile_width": header.tile_width // d, "tile_height": header.tile_height // d,
            **({"codec_strings": dict(cs)} if isinstance(cs, dict) else {})}


def single_rung_header(header: StreamHeader, rung: int) -> StreamHeader:
    """The header of rung ``rung`` as a stream of its own: what a one-rung encoder at that
    rung's settings writes (no ``extra.ladder``; ``lsb_qp`` and ``extra.bitrate`` the
    rung's). What a one-rung copy of a ladder recording (an MP4 export, say) carries."""
    rungs = rungs_of(header)
    if not 0 <= rung < len(rungs):
        raise LadderError(f"rung {rung} does not exist: the stream has rungs 0..{len(rungs) - 1}")
    extra = {k: v for k, v in (header.extra or {}).items() if k not in ("ladder", "rung", "bitrate")}
    if rungs[rung].get("bitrate"):
        extra["bitrate"] = int(rungs[rung]["bitrate"])
    elif "ladder" not in (header.extra or {}) and "bitrate" in (header.extra or {}):
        extra["bitrate"] = header.extra["bitrate"]
    return dataclasses.replace(header, lsb_qp=int(rungs[rung].get("lsb_qp", header.lsb_qp)), extra=extra,
                               **_rung_size(header, rungs[rung]))
