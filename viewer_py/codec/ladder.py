"""Bitrate ladders (docs/FORMAT.md 5.3): Gaussian maps -> ladder records, one lossless MSB
stream and one LSB stream per rung.

    enc = LadderEncoder(views, width, height, fps, rungs=[24, 32, 44])
    for maps in frames:
        for rec in enc.encode(maps):        # ladder records (bytes)
            writer.append(rec)              # or producer.send_record(rec)

Everything but the LSB encodes is shared by the rungs (ranges, keyframes, quantization,
packing, padding and the MSB encode: codec/encoder.py BaseStreamEncoder), so rung ``r``'s
frame record (``records.split_ladder``) is byte for byte what ``StreamEncoder`` at that
rung's settings writes for the same maps, and every decoder plays it unchanged.

Half-resolution rungs (``Rung(qp, downsample=2)``, last): the maps downsampled 2x per axis
(format/downsample.py), encoded by a ladder encoder of their own at half the tile size, with
the full-resolution rungs' ranges and keyframes (``forced``): their own MSB stream, shared by
the half rungs, and one LSB stream each. Rung ``r``'s frame record is then what that
half-size encoder writes for the downsampled maps with those ranges and keyframes.
"""
from __future__ import annotations

from typing import Sequence

from ..format.downsample import FACTOR, downsample_maps
from ..format.ladder import HALF, ladder_entries
from ..format.records import MAX_RUNGS, LadderRecord, parse_record
from .encoder import BaseStreamEncoder, Rung, StreamEncoder


def as_rungs(rungs: Sequence[Rung | int | tuple[int, int]]) -> list[Rung]:
    """``[24, 32, 44]`` (LSB QPs), (QP, downsample) pairs (format/ladder.py parse_rungs) or
    Rung objects -> Rungs, best first. ValueError when the order is not best first (QPs
    increasing, or bitrates decreasing, within the full-resolution rungs and within the
    half-resolution ones, which come last)."""
    out = [r if isinstance(r, Rung) else Rung(qp=int(r[0]), downsample=int(r[1])) if isinstance(r, tuple)
           else Rung(qp=int(r)) for r in rungs]
    for i, r in enumerate(out):
        if r.downsample not in (1, HALF):
            raise ValueError(f"rung {i}: downsample must be 1 or {HALF}, got {r.downsample}")
    if out and out[0].downsample != 1:
        raise ValueError("rung 0 is at full resolution (half-resolution rungs come last)")
    for i in range(1, len(out)):
        a, b = out[i - 1], out[i]
        if b.downsample < a.downsample:
            raise ValueError(f"rung {i}: a full-resolution rung after a half-resolution one (those come last)")
        if b.downsample != a.downsample:
            continue
        if a.bitrate or b.bitrate:
            if not (a.bitrate and b.bitrate and b.bitrate < a.bitrate):
                raise ValueError(f"rung {i}: bitrate rungs go best first (decreasing bitrates), "
                                 f"got {a.bitrate} then {b.bitrate}")
        elif b.qp <= a.qp:
            raise ValueError(f"rung {i}: rungs go best first (increasing LSB QP), got QP {a.qp} then {b.qp}")
    return out


class LadderEncoder(BaseStreamEncoder):
    """GaussianMaps -> ladder records: the frame's fixed part, cameras and MSB access unit
    once, one LSB access unit per rung. ``rungs``: LSB QPs or :class:`Rung` (constant QP or
    a bitrate for the rung's two streams together), best first. The other keyword arguments
    are StreamEncoder's (``codec``, ``gop``, ``preset``...). The header declares the rungs in
    ``extra.ladder`` (format/ladder.py)."""

    def __init__(self, views: int, width: int, height: int, fps: float = 30.0, *, rungs: Sequence[Rung | int],
                 **kwargs):
        for name in ("qp", "bitrate"):
            if name in kwargs:
                raise TypeError(f"LadderEncoder takes each rung's settings in rungs=, not {name}=")
        rungs = as_rungs(rungs)
        if len(rungs) > MAX_RUNGS:
            raise ValueError(f"a ladder has at most {MAX_RUNGS} rungs, got {len(rungs)}")
        full = [r for r in rungs if r.downsample == 1]
        half = [r for r in rungs if r.downsample == HALF]
        super().__init__(views, width, height, fps, rungs=full, **kwargs)
        self.half: LadderEncoder | None = None
        entries = ladder_entries([(r.qp, r.bitrate) for r in full])
        if half:
            if kwargs.get("codec") == "av1":
                raise ValueError("half-resolution rungs are available for hevc and vp9 (AV1's encoder runs "
                                 "out of process, a frame behind)")
            if (width // FACTOR) % 2 or (height // FACTOR) % 2:
                raise ValueError(f"a half-resolution rung needs a tile size that halves to an even one, "
                                 f"got {width}x{height}")
            self.half = LadderEncoder(views, width // FACTOR, height // FACTOR, fps,
                                      rungs=[Rung(r.qp, r.bitrate) for r in half], **kwargs)
            # (the codec strings of the half-size canvases: what a viewer of the rung configures)
            entries += [{**e, "downsample": HALF, "codec_strings": self.half.header.codec_strings}
                        for e in ladder_entries([(r.qp, r.bitrate) for r in half])]
        self.header.extra = {**self.header.extra, "ladder": entries}

    @property
    def rungs(self) -> list[Rung]:
        return [s.rung for s in self.lsb_streams] + ([Rung(r.qp, r.bitrate, HALF) for r in self.half.rungs]
                                                     if self.half is not None else [])

    def _encode_more(self, maps, meta: dict, timestamp: float | None) -> None:
        """The half-resolution rungs of this frame: the downsampled maps, with its ranges and
        keyframe decision."""
        if self.half is None:
            return
        recs = self.half.encode(downsample_maps(maps), timestamp, forced=(meta["ranges"], meta["key"]))
        if len(recs) != 1:
            raise RuntimeError(f"frame {maps.frame_index}: the half-resolution encoder returned {len(recs)} records")
        rec, _ = parse_record(recs[0])
        meta["half"] = rec

    def flush(self) -> list[bytes]:
        if self.half is not None and self.half.flush():
            raise RuntimeError("the half-resolution encoder held frames back")
        return super().flush()

    def _record(self, meta: dict) -> bytes:
        half = meta.get("half")
        return LadderRecord(meta["index"], meta["ts"], meta["key"], meta["ranges"], meta["cameras"], meta["msb"],
                            list(meta["lsb"]) + (list(half.lsbs) if half else []),
                            half.msb if half else b"", half.n_rungs if half else 0).to_bytes()


def make_encoder(views: int, width: int, height: int, fps: float = 30.0, *, rungs=None, **kwargs):
    """A StreamEncoder (frame records), or a LadderEncoder when ``rungs`` is given."""
    if rungs is None:
        return StreamEncoder(views, width, height, fps, **kwargs)
    return LadderEncoder(views, width, height, fps, rungs=rungs, **kwargs)
