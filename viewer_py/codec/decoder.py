"""Decoding: frame records -> paired MSB/LSB planes (exact bytes, no colour conversion).

The planes are read straight from the decoder's buffers (line padding stripped); nothing
goes through an RGB conversion. Reassembly into Gaussians is viewer_py/decode/reassemble.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import av
import numpy as np

from ..format.canvas import canvas_shapes
from ..format.records import FrameRecord, StreamHeader

DECODERS = {"hevc": "hevc", "vp9": "vp9", "av1": "libdav1d"}


class DecodeError(RuntimeError):
    """A video access unit could not be decoded (corrupt data, missing reference...)."""


@dataclass
class DecodedPlanes:
    """The decoded canvases of one frame, plus its record (metadata)."""

    record: FrameRecord
    msb: np.ndarray  # uint8 (3H, NW)
    lsb: np.ndarray  # uint8 (3, 5H, NW): planar, plane c = LSB channel c


def frame_planes(frame: av.VideoFrame) -> list[np.ndarray]:
    """The frame's planes as uint8 arrays (copies), line padding removed."""
    if frame.format.name not in ("gray", "yuv420p", "yuv444p", "yuvj420p", "yuvj444p"):
        raise DecodeError(f"decoder returned pixel format {frame.format.name}, expected 8-bit gray/yuv")
    out = []
    for plane in frame.planes:
        a = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
        out.append(a[:, : plane.width].copy())
    return out


class PlaneDecoder:
    """One video stream. ``threads``: "slice" (no added delay, for live viewing) or
    "frame" (more parallel, frames come out a few packets late; for offline decoding)."""

    def __init__(self, codec: str, threads: str = "slice", thread_count: int = 0):
        if codec not in DECODERS:
            raise DecodeError(f"no decoder for codec {codec!r}")
        self.ctx = av.CodecContext.create(DECODERS[codec], "r")
        self.ctx.thread_type = {"slice": "SLICE", "frame": "FRAME", "auto": "AUTO"}[threads]
        self.ctx.thread_count = thread_count
        if codec == "av1" and threads == "slice":
            # dav1d pipelines frames across its threads (2+ frames of delay): one frame out
            # per packet is what live viewing needs.
            self.ctx.options = {"max_frame_delay": "1"}

    def decode(self, data: bytes | None, pts: int) -> list[av.VideoFrame]:
        try:
            if data is None:
                return list(self.ctx.decode(None))
            pkt = av.Packet(data)
            pkt.pts = pts
            pkt.dts = pts
            return list(self.ctx.decode(pkt))
        except av.error.FFmpegError as e:
            raise DecodeError(f"video decode failed at frame pts {pts}: {e}") from e


class StreamDecoder:
    """Records in, DecodedPlanes out (in order). Start at a keyframe: a P-frame without its
    reference decodes to garbage, so non-key records before the first keyframe (and after
    :meth:`reset`) are skipped and counted in ``skipped``."""

    def __init__(self, header: StreamHeader, threads: str = "slice"):
        self.header = header
        self.threads = threads
        (self.msb_shape, lsb_shape) = canvas_shapes(header.views, header.tile_height, header.tile_width)
        self.lsb_shape = lsb_shape[:2]
        self.skipped = 0
        self.reset()

    def reset(self) -> None:
        self.msb = PlaneDecoder(self.header.codec, self.threads)
        self.lsb = PlaneDecoder(self.header.codec, self.threads)
        self._records: dict[int, FrameRecord] = {}
        self._msb_out: dict[int, np.ndarray] = {}
        self._lsb_out: dict[int, np.ndarray] = {}
        self._started = False
        self._pts = 0

    def decode(self, record: FrameRecord) -> list[DecodedPlanes]:
        if record.n_views != self.header.views:
            raise DecodeError(f"frame {record.frame_index}: {record.n_views} cameras, the stream has {self.header.views} views")
        if not self._started:
            if not record.keyframe:
                self.skipped += 1
                return []
            self._started = True
        pts = self._pts
        self._pts += 1
        self._records[pts] = record
        for f in self.msb.decode(record.msb, pts):
            self._msb_out[int(f.pts)] = self._check(frame_planes(f)[0], self.msb_shape, "MSB", f.pts)
        for f in self.lsb.decode(record.lsb, pts):
            planes = frame_planes(f)
            if len(planes) != 3:
                raise DecodeError(f"LSB stream decoded to {len(planes)} planes, expected 3 (4:4:4)")
            for p in planes:
                self._check(p, self.lsb_shape, "LSB", f.pts)
            self._lsb_out[int(f.pts)] = np.stack(planes)
        return self._drain()

    def flush(self) -> list[DecodedPlanes]:
        for f in self.msb.decode(None, -1):
            self._msb_out[int(f.pts)] = frame_planes(f)[0]
        for f in self.lsb.decode(None, -1):
            self._lsb_out[int(f.pts)] = np.stack(frame_planes(f))
        return self._drain()

    @staticmethod
    def _check(plane: np.ndarray, shape, name: str, pts) -> np.ndarray:
        if plane.shape != tuple(shape):
            raise DecodeError(f"{name} plane is {plane.shape}, the stream header says {tuple(shape)} (pts {pts})")
        return plane

    def _drain(self) -> list[DecodedPlanes]:
        out = []
        for pts in sorted(self._records):
            if pts not in self._msb_out or pts not in self._lsb_out:
                break
            out.append(DecodedPlanes(self._records.pop(pts), self._msb_out.pop(pts), self._lsb_out.pop(pts)))
        return out
