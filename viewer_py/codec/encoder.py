"""Encoding: Gaussian maps -> quantized codes -> canvases -> two video streams -> records.

``StreamEncoder`` is the producer side of the SDK: feed it GaussianMaps frames, get frame
records (bytes identical on every transport and in recording files).
"""
from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from fractions import Fraction
from typing import Sequence

import av
import numpy as np

from ..format.canvas import canvas_shapes, pack
from ..format.padding import PAD_BLOCK, pad_lsb
from ..format.maps import GaussianMaps
from ..format.quantize import DEFAULT_RANGE_MARGIN, Ranges, compute_ranges, quantize
from ..format.records import MAX_RUNGS, FrameRecord, StreamHeader
from .backends import Backend, select_backend
from .defaults import DEFAULT_QP

log = logging.getLogger(__name__)

MAX_QP = 51
# Padding pays for every codec (fewer bits at every quality, docs/RATE_DISTORTION.md): in
# 8x8 blocks BD-rate -26% for VP9 and -4.4% for AV1 (whole-tile padding was +0.8% for AV1,
# which codes a zero background well, so it was off there before).
DEFAULT_PADDING = {"hevc": True, "vp9": True, "av1": True}


class PlaneEncoder:
    """One video stream: a canvas of uint8 planes in, one access unit per frame out."""

    def __init__(self, backend: Backend, pix_fmt: str, width: int, height: int, fps: float,
                 lossless: bool, qp: int, threads: int = 0, settings: dict | None = None):
        self.pix_fmt = pix_fmt
        self.ctx = av.CodecContext.create(backend.encoder, "w")
        self.ctx.width, self.ctx.height, self.ctx.pix_fmt = width, height, pix_fmt
        rate = Fraction(fps).limit_denominator(1001)
        self.ctx.time_base = 1 / rate
        self.ctx.framerate = rate
        self.ctx.thread_count = threads
        self.ctx.options = backend.options(lossless, qp, fps, **(settings or {}))
        self.ctx.open()

    def encode(self, canvas: np.ndarray, pts: int, keyframe: bool) -> list[av.Packet]:
        """``canvas``: (H, W) luma-only or (H, W, 3) 4:4:4 channels. Missing chroma of a
        luma-only canvas is set to 128 (neutral), which codes to almost nothing."""
        frame = av.VideoFrame(self.ctx.width, self.ctx.height, self.pix_fmt)
        for i, plane in enumerate(frame.planes):
            dst = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[:, : plane.width]
            if canvas.ndim == 2:
                dst[:] = canvas if i == 0 else 128
            else:
                dst[:] = canvas[..., i]
        frame.pts = pts
        frame.pict_type = av.video.frame.PictureType.I if keyframe else av.video.frame.PictureType.NONE
        return list(self.ctx.encode(frame))

    def flush(self) -> list[av.Packet]:
        return list(self.ctx.encode(None))


def padding_name(padding: bool, block: int) -> str:
    """The header's ``extra.padding``: "none", "push-pull" (whole tiles) or "push-pull-8x8"."""
    return "none" if not padding else f"push-pull-{block}x{block}" if block else "push-pull"


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[mask]`` for a per-pixel map ``a`` (N, H, W[, k]) and ``idx = np.flatnonzero(mask)``."""
    return a.reshape(-1, *a.shape[3:]).take(idx, axis=0)


class _Inline:
    """The executor interface, run at once in the caller's thread (``parallel=False``)."""

    def submit(self, fn, *args) -> Future:
        f = Future()
        f.set_result(fn(*args))
        return f


def make_plane_encoder(backend: Backend, *args, **kwargs):
    """PlaneEncoder (PyAV, in process) or, for libaom-av1, the ffmpeg-subprocess encoder."""
    if backend.encoder == "libaom-av1":
        from .av1_ffmpeg import AV1PlaneEncoder
        return AV1PlaneEncoder(backend, *args, **kwargs)
    return PlaneEncoder(backend, *args, **kwargs)


@dataclass(frozen=True)
class Rung:
    """The LSB settings of one rung: a constant ``qp`` (0..51, 0 = lossless), or, when
    ``bitrate`` > 0, that target in bit/s for the rung's two streams together (what
    ``StreamEncoder(bitrate=...)`` means: the MSB stream takes what it needs, this rung's LSB
    stream gets the rest)."""

    qp: int = DEFAULT_QP
    bitrate: int = 0
    downsample: int = 1  # 2: a half-resolution rung of a ladder (codec/ladder.py)


@dataclass
class _LsbStream:
    """One rung's LSB video stream: its settings and its encoder (for a bitrate rung a new
    encoder every GOP, budgeted from the MSB stream's rate)."""

    rung: Rung
    encoder: object  # PlaneEncoder | AV1PlaneEncoder | None (a bitrate rung before its first keyframe)


class BaseStreamEncoder:
    """Gaussian maps -> one frame's records, with aligned keyframes in every stream: the
    ranges, quantization, packing and padding are done once per frame, the lossless MSB
    canvas goes to one encoder and the LSB canvas to one encoder per rung (``rungs``, rung 0
    first). :class:`StreamEncoder` is the one-rung case (frame records);
    ``codec.ladder.LadderEncoder`` the bitrate ladder (ladder records, docs/FORMAT.md 5.3).
    Every rung's encoder sees the same canvases, keyframe decisions and pts as a one-rung
    encoder of that rung's settings would, so each rung's access units are byte for byte
    what that encoder writes.

    Keyframes: every ``gop`` frames, and also whenever a frame leaves the keyframe's
    quantization ranges (``range_mode="keyframe"``): ranges change only at keyframes, so
    inter-frame prediction within a GOP sees stable codes. ``range_mode="frame"`` recomputes
    tight ranges every frame (for measuring the difference). ``ranges`` fixes them for the
    whole stream (importers that surveyed a whole sequence first, viewer_py/interop.py);
    keyframes then come every ``gop`` frames only.

    Rate, per rung (:class:`Rung`): constant LSB QP, or a bitrate for the rung's two
    streams together, its LSB part re-budgeted at every keyframe from the MSB stream's rate
    over the GOP before. ``preset`` "live" | "offline", ``tuning`` "data" | "legacy": see
    Backend.options. ``padding``: fill empty LSB pixels smoothly (format/padding.py) instead
    of leaving them 0; default per codec (DEFAULT_PADDING); ``pad_block``: within blocks of
    that size (0: whole tiles, the first padding, for measuring). ``parallel``: encode the MSB
    stream (and the LSB streams of rungs 1.. of a ladder) in worker threads while this one
    pads and encodes rung 0's LSB stream (False: one after the other, for measuring)."""

    def __init__(self, views: int, width: int, height: int, fps: float = 30.0, *, rungs: Sequence[Rung],
                 codec: str = "hevc", gop: int = 30, fold: bool = True, range_mode: str = "keyframe",
                 hardware: str = "auto", profile: str = "", range_margin: float = DEFAULT_RANGE_MARGIN,
                 ranges: Ranges | None = None,
                 preset: str = "live", tuning: str = "data", padding: bool | None = None,
                 lsb_overrides: dict | None = None, msb_overrides: dict | None = None, parallel: bool = True,
                 pad_block: int = PAD_BLOCK):
        rungs = list(rungs)
        if not 1 <= len(rungs) <= MAX_RUNGS:
            raise ValueError(f"a stream has 1..{MAX_RUNGS} rungs, got {len(rungs)}")
        for r in rungs:
            if not 0 <= r.qp <= MAX_QP:
                raise ValueError(f"LSB QP must be in 0..{MAX_QP} (0 = lossless), got {r.qp}")
            if r.bitrate < 0:
                raise ValueError(f"bitrate must be >= 0 bit/s (0 = constant QP), got {r.bitrate}")
            if r.bitrate and codec == "av1":
                raise ValueError("bitrate mode is available for hevc and vp9; use a constant --qp with av1")
        if gop < 1:
            raise ValueError(f"GOP length must be >= 1, got {gop}")
        if range_mode not in ("keyframe", "frame"):
            raise ValueError(f"range mode must be 'keyframe' or 'frame', got {range_mode!r}")
        if width % 2 or height % 2:
            raise ValueError(f"tile size must be even (4:2:0 carriers), got {width}x{height}")
        self.backend = select_backend(codec, hardware)
        self.views, self.width, self.height, self.fps = views, width, height, fps
        self.gop, self.fold, self.range_mode = gop, fold, range_mode
        self.qp, self.bitrate = rungs[0].qp, rungs[0].bitrate  # rung 0's: the header's lsb_qp
        self.range_margin = range_margin
        (mh, mw), (lh, lw, _) = canvas_shapes(views, height, width)
        self.padding = DEFAULT_PADDING[codec] if padding is None else padding
        if pad_block < 0:
            raise ValueError(f"pad_block must be >= 0 (0 = whole tiles), got {pad_block}")
        self.pad_block = pad_block
        self._lsb_shape = (lw, lh)
        self._settings = {"preset": preset, "tuning": tuning}
        self._lsb_overrides = lsb_overrides
        self.msb_encoder = make_plane_encoder(self.backend, self.backend.msb_pix_fmt, mw, mh, fps, True, 0,
                                              settings={**self._settings, "overrides": msb_overrides})
        # a bitrate rung gets its encoder at the first keyframe, when the MSB rate is known
        self.lsb_streams = [_LsbStream(r, None if r.bitrate else self._lsb_plane_encoder(r, 0)) for r in rungs]
        self._budgeted = any(r.bitrate for r in rungs)
        self._msb_gop_bits: list[int] = []  # MSB bits of the current GOP (bitrate rungs)
        self._msb_rate = 0.0  # MSB bit/s over the last GOP (bitrate rungs)
        extra = {"preset": preset, "tuning": tuning, "padding": padding_name(self.padding, pad_block)}
        if self.bitrate and len(rungs) == 1:
            extra["bitrate"] = int(self.bitrate)
        self.header = StreamHeader(
            codec=self.backend.codec, views=views, tile_width=width, tile_height=height, fps=float(fps),
            gop=gop, fold=fold, range_mode=range_mode, lsb_qp=self.qp, encoder=self.backend.encoder,
            msb_pix_fmt=self.backend.msb_pix_fmt, lsb_pix_fmt=self.backend.lsb_pix_fmt,
            codec_strings=self.backend.codec_strings(mw, mh, fps), profile=profile, extra=extra,
        )
        self._ranges: Ranges | None = None
        self.fixed_ranges = ranges
        self._since_key = 0
        self._count = 0
        self._pending: dict[int, dict] = {}  # pts -> metadata + packets, until every stream delivers
        self.last_codes = None  # codes of the last encoded frame (tests compare decodes to them)
        self.last_canvases = None  # (msb, lsb) canvases of the last frame, as sent to the encoders
        self.forced_keyframes = 0
        # The MSB encode (and rungs 1.. of a ladder) run in worker threads while the caller's
        # thread pads and encodes rung 0's LSB canvas: PyAV drops the GIL in
        # avcodec_send_frame, numpy in its loops, so the streams' encodes overlap
        # (docs/RATE_DISTORTION.md, "Speed"). Each stream's frames still go through its own
        # encoder in order, so the bytes are unchanged.
        self._workers = ThreadPoolExecutor(len(rungs), thread_name_prefix="stream-encode") if parallel else None

    @property
    def n_rungs(self) -> int:
        return len(self.lsb_streams)

    @property
    def lsb_encoder(self):
        """Rung 0's LSB encoder (the only one of a one-rung stream)."""
        return self.lsb_streams[0].encoder

    def _choose_ranges(self, pos: np.ndarray, logs: np.ndarray) -> tuple[Ranges, bool]:
        """``pos``, ``logs``: positions and natural-log scales of the frame's valid Gaussians."""
        key = self._ranges is None or self._since_key >= self.gop
        if self.fixed_ranges is not None:
            self._ranges = self.fixed_ranges
            return self.fixed_ranges, key
        if self.range_mode == "frame":
            return compute_ranges(pos, logs, margin=0.0), key
        if not key and not self._ranges.contains(pos, logs):
            key = True  # leaving the ranges mid-GOP: start a new GOP rather than clamp
            self.forced_keyframes += 1
        if key:
            self._ranges = compute_ranges(pos, logs, margin=self.range_margin)
        return self._ranges, key

    def encode(self, maps: GaussianMaps, timestamp: float | None = None, *,
               forced: tuple[Ranges, bool] | None = None) -> list[bytes]:
        """Encode one frame; return the records completed so far (normally exactly this
        frame's, since every backend runs with zero latency). ``forced``: this frame's
        ranges and keyframe decision, taken from another encoder (a ladder's half-resolution
        rungs follow its full-resolution ones)."""
        if (maps.n_views, maps.height, maps.width) != (self.views, self.height, self.width):
            raise ValueError(
                f"frame {maps.frame_index}: maps are {maps.n_views} x {maps.height}x{maps.width}, "
                f"the stream is {self.views} x {self.height}x{self.width}"
            )
        m = maps.mask
        # the valid Gaussians' rows by flat index (as maps.x[m] orders them; a take is about
        # 10x faster than a boolean gather of these (N, H, W, k) maps)
        idx = np.flatnonzero(m)
        pos, scales = _rows(maps.positions, idx), _rows(maps.scales, idx)
        logs = np.log(scales.astype(np.float64))
        ranges, key = self._choose_ranges(pos, logs) if forced is None else forced
        codes = quantize(pos, scales, _rows(maps.rotations, idx), _rows(maps.colors, idx), _rows(maps.opacities, idx),
                         ranges, log_scales=logs)
        self.last_codes = codes
        msb, lsb = pack(codes, m, self.fold)
        pts = self._count
        self._count += 1
        self._since_key = 1 if key else self._since_key + 1
        self._pending[pts] = {
            "index": maps.frame_index, "ts": maps.timestamp if timestamp is None else timestamp,
            "key": key, "ranges": ranges, "cameras": maps.cameras.astype(np.float32),
            "lsb": [None] * self.n_rungs,
        }
        if hasattr(self.msb_encoder, "send"):
            # out-of-process encoders (AV1 through ffmpeg): every stream encodes in parallel
            self.msb_encoder.send(msb, pts, key)
            self._pad(lsb, m, msb)
            for s in self.lsb_streams:
                s.encoder.send(lsb, pts, key)
            self._collect_msb(self.msb_encoder.receive())
            for r, s in enumerate(self.lsb_streams):
                self._collect_lsb(r, s.encoder.receive())
            return self._drain()
        workers = self._workers or _Inline()
        msb_job = workers.submit(self.msb_encoder.encode, msb, pts, key)
        jobs = [msb_job]
        msb_done = False
        try:
            self._pad(lsb, m, msb)
            if self._budgeted and key:
                # the new GOP's LSB budgets depend on this keyframe's MSB size: wait for it
                self._collect_msb(msb_job.result())
                msb_done = True
            jobs += [workers.submit(s.encoder.encode, lsb, pts, key) for s in self.lsb_streams[1:]]
            rung0 = self.lsb_streams[0].encoder.encode(lsb, pts, key)
        finally:
            wait(jobs)  # never leave an encoder busy on an error
        if not msb_done:
            self._collect_msb(msb_job.result())
        self._collect_lsb(0, rung0)
        for r, job in enumerate(jobs[1:], 1):
            self._collect_lsb(r, job.result())
        self._encode_more(maps, self._pending[pts], timestamp)
        return self._drain()

    def _encode_more(self, maps: GaussianMaps, meta: dict, timestamp: float | None) -> None:
        """Streams beyond the MSB and LSB ones, for the frame of ``meta`` (none here)."""

    def _pad(self, lsb: np.ndarray, mask: np.ndarray, msb: np.ndarray) -> None:
        if self.padding:
            pad_lsb(lsb, mask, inplace=True, block=self.pad_block)  # pack's fresh canvas
        self.last_canvases = (msb, lsb)

    def _lsb_plane_encoder(self, rung: Rung, bitrate: int):
        lw, lh = self._lsb_shape
        return make_plane_encoder(self.backend, self.backend.lsb_pix_fmt, lw, lh, self.fps, rung.qp == 0 and not bitrate,
                                  rung.qp, settings={**self._settings, "overrides": self._lsb_overrides, "bitrate": bitrate})

    def _collect_msb(self, packets: list[av.Packet]) -> None:
        self._collect("msb", packets)
        if self._budgeted:
            for p in packets:
                self._budget(int(p.pts))

    def _budget(self, pts: int) -> None:
        """Bitrate rungs: at a keyframe, a new LSB encoder per bitrate rung whose target is
        what the MSB stream leaves of the rung's rate (the MSB rate over the last GOP; for the
        first GOP, half its keyframe's rate, since lossless P-frames cost much less than the
        keyframe). Called once per frame, with that frame's MSB access unit."""
        meta = self._pending[pts]
        msb_bits = 8 * len(meta["msb"])
        if meta["key"]:
            if self._msb_gop_bits:
                self._msb_rate = sum(self._msb_gop_bits) / len(self._msb_gop_bits) * self.fps
            else:
                self._msb_rate = 0.5 * msb_bits * self.fps
            self._msb_gop_bits = []
            for r, s in enumerate(self.lsb_streams):
                if not s.rung.bitrate:
                    continue
                if s.encoder is not None:
                    self._collect_lsb(r, s.encoder.flush())
                target = int(max(0.1 * s.rung.bitrate, s.rung.bitrate - self._msb_rate))
                s.encoder = self._lsb_plane_encoder(s.rung, target)
        self._msb_gop_bits.append(msb_bits)

    def flush(self) -> list[bytes]:
        self._collect("msb", self.msb_encoder.flush())
        for r, s in enumerate(self.lsb_streams):
            if s.encoder is not None:
                self._collect_lsb(r, s.encoder.flush())
        if self._workers is not None:
            self._workers.shutdown()
        out = self._drain()
        if self._pending:
            raise RuntimeError(f"encoder lost frames {sorted(self._pending)}: a stream produced no packet")
        return out

    def _collect_lsb(self, rung: int, packets: list[av.Packet]) -> None:
        self._collect("lsb" if self.n_rungs == 1 else f"rung {rung} lsb", packets, rung)

    def _collect(self, stream: str, packets: list[av.Packet], rung: int | None = None) -> None:
        """Store each packet's bytes with its frame: the MSB stream's (``rung`` None) or the
        LSB stream of ``rung``."""
        for p in packets:
            meta = self._pending.get(int(p.pts))
            if meta is None:
                raise RuntimeError(f"{stream} encoder produced a packet for unknown pts {p.pts}")
            if (meta.get("msb") if rung is None else meta["lsb"][rung]) is not None:
                raise RuntimeError(f"{stream} encoder produced two packets for frame pts {p.pts} (hidden frames?)")
            if bool(p.is_keyframe) != meta["key"]:
                raise RuntimeError(f"{stream} keyframe flag {p.is_keyframe} differs from the forced {meta['key']} at pts {p.pts}")
            if rung is None:
                meta["msb"] = bytes(p)
            else:
                meta["lsb"][rung] = bytes(p)

    def _drain(self) -> list[bytes]:
        out = []
        for pts in sorted(self._pending):
            meta = self._pending[pts]
            if meta.get("msb") is None or any(a is None for a in meta["lsb"]):
                break
            del self._pending[pts]
            out.append(self._record(meta))
        return out

    def _record(self, meta: dict) -> bytes:
        """One frame's record from its metadata and access units."""
        raise NotImplementedError


class StreamEncoder(BaseStreamEncoder):
    """Gaussian maps -> frame records: one MSB and one LSB stream (see BaseStreamEncoder).

    Rate: constant LSB ``qp``, or ``bitrate`` (bit/s for both streams together; the
    lossless MSB stream takes what it needs, the LSB stream gets the rest, re-budgeted at
    every keyframe from the MSB stream's rate over the GOP before)."""

    def __init__(self, views: int, width: int, height: int, fps: float = 30.0, *, codec: str = "hevc",
                 qp: int = DEFAULT_QP, gop: int = 30, fold: bool = True, range_mode: str = "keyframe",
                 hardware: str = "auto", profile: str = "", range_margin: float = DEFAULT_RANGE_MARGIN,
                 ranges: Ranges | None = None,
                 preset: str = "live", tuning: str = "data", padding: bool | None = None, bitrate: int = 0,
                 lsb_overrides: dict | None = None, msb_overrides: dict | None = None, parallel: bool = True,
                 pad_block: int = PAD_BLOCK):
        super().__init__(views, width, height, fps, rungs=[Rung(qp, bitrate)], codec=codec, gop=gop, fold=fold,
                         range_mode=range_mode, hardware=hardware, profile=profile, range_margin=range_margin,
                         ranges=ranges, preset=preset, tuning=tuning, padding=padding, lsb_overrides=lsb_overrides,
                         msb_overrides=msb_overrides, parallel=parallel, pad_block=pad_block)

    def _record(self, meta: dict) -> bytes:
        return FrameRecord(meta["index"], meta["ts"], meta["key"], meta["ranges"], meta["cameras"], meta["msb"],
                           meta["lsb"][0]).to_bytes()
