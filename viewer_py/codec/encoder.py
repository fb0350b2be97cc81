"""Encoding: Gaussian maps -> quantized codes -> canvases -> two video streams -> records.

``StreamEncoder`` is the producer side of the SDK: feed it GaussianMaps frames, get frame
records (bytes identical on every transport and in recording files).
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import Future, ThreadPoolExecutor
from fractions import Fraction

import av
import numpy as np

from ..format.canvas import canvas_shapes, pack
from ..format.padding import PAD_BLOCK, pad_lsb
from ..format.maps import GaussianMaps
from ..format.quantize import DEFAULT_RANGE_MARGIN, Ranges, compute_ranges, quantize
from ..format.records import FrameRecord, StreamHeader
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


class StreamEncoder:
    """Gaussian maps -> frame records, with aligned keyframes in both streams.

    Keyframes: every ``gop`` frames, and also whenever a frame leaves the keyframe's
    quantization ranges (``range_mode="keyframe"``): ranges change only at keyframes, so
    inter-frame prediction within a GOP sees stable codes. ``range_mode="frame"`` recomputes
    tight ranges every frame (for measuring the difference). ``ranges`` fixes them for the
    whole stream (importers that surveyed a whole sequence first, viewer_py/interop.py);
    keyframes then come every ``gop`` frames only.

    Rate: constant LSB ``qp``, or ``bitrate`` (bit/s for both streams together; the
    lossless MSB stream takes what it needs, the LSB stream gets the rest, re-budgeted at
    every keyframe from the MSB stream's rate over the GOP before). ``preset`` "live" |
    "offline", ``tuning`` "data" | "legacy": see Backend.options. ``padding``: fill empty
    LSB pixels smoothly (format/padding.py) instead of leaving them 0; default per codec
    (DEFAULT_PADDING); ``pad_block``: within blocks of that size (0: whole tiles, the first
    padding, for measuring). ``parallel``: encode the MSB stream in a second thread while this
    one pads and encodes the LSB stream (False: one after the other, for measuring)."""

    def __init__(self, views: int, width: int, height: int, fps: float = 30.0, *, codec: str = "hevc",
                 qp: int = DEFAULT_QP, gop: int = 30, fold: bool = True, range_mode: str = "keyframe",
                 hardware: str = "auto", profile: str = "", range_margin: float = DEFAULT_RANGE_MARGIN,
                 ranges: Ranges | None = None,
                 preset: str = "live", tuning: str = "data", padding: bool | None = None, bitrate: int = 0,
                 lsb_overrides: dict | None = None, msb_overrides: dict | None = None, parallel: bool = True,
                 pad_block: int = PAD_BLOCK):
        if not 0 <= qp <= MAX_QP:
            raise ValueError(f"LSB QP must be in 0..{MAX_QP} (0 = lossless), got {qp}")
        if gop < 1:
            raise ValueError(f"GOP length must be >= 1, got {gop}")
        if range_mode not in ("keyframe", "frame"):
            raise ValueError(f"range mode must be 'keyframe' or 'frame', got {range_mode!r}")
        if width % 2 or height % 2:
            raise ValueError(f"tile size must be even (4:2:0 carriers), got {width}x{height}")
        if bitrate < 0:
            raise ValueError(f"bitrate must be >= 0 bit/s (0 = constant QP), got {bitrate}")
        if bitrate and codec == "av1":
            raise ValueError("bitrate mode is available for hevc and vp9; use a constant --qp with av1")
        self.backend = select_backend(codec, hardware)
        self.views, self.width, self.height, self.fps = views, width, height, fps
        self.qp, self.gop, self.fold, self.range_mode = qp, gop, fold, range_mode
        self.range_margin = range_margin
        (mh, mw), (lh, lw, _) = canvas_shapes(views, height, width)
        self.padding = DEFAULT_PADDING[codec] if padding is None else padding
        if pad_block < 0:
            raise ValueError(f"pad_block must be >= 0 (0 = whole tiles), got {pad_block}")
        self.pad_block = pad_block
        self.bitrate = bitrate
        self._lsb_shape = (lw, lh)
        self._settings = {"preset": preset, "tuning": tuning}
        self._lsb_overrides = lsb_overrides
        self.msb_encoder = make_plane_encoder(self.backend, self.backend.msb_pix_fmt, mw, mh, fps, True, 0,
                                              settings={**self._settings, "overrides": msb_overrides})
        self.lsb_encoder = None if bitrate else self._lsb_plane_encoder(0)
        self._msb_gop_bits: list[int] = []  # MSB bits of the current GOP (bitrate mode)
        self._msb_rate = 0.0  # MSB bit/s over the last GOP (bitrate mode)
        extra = {"preset": preset, "tuning": tuning, "padding": padding_name(self.padding, pad_block)}
        if bitrate:
            extra["bitrate"] = int(bitrate)
        self.header = StreamHeader(
            codec=self.backend.codec, views=views, tile_width=width, tile_height=height, fps=float(fps),
            gop=gop, fold=fold, range_mode=range_mode, lsb_qp=qp, encoder=self.backend.encoder,
            msb_pix_fmt=self.backend.msb_pix_fmt, lsb_pix_fmt=self.backend.lsb_pix_fmt,
            codec_strings=self.backend.codec_strings(mw, mh, fps), profile=profile, extra=extra,
        )
        self._ranges: Ranges | None = None
        self.fixed_ranges = ranges
        self._since_key = 0
        self._count = 0
        self._pending: dict[int, dict] = {}  # pts -> metadata + packets, until both streams deliver
        self.last_codes = None  # codes of the last encoded frame (tests compare decodes to them)
        self.last_canvases = None  # (msb, lsb) canvases of the last frame, as sent to the encoders
        self.forced_keyframes = 0
        # The MSB encode runs in this thread while the caller's thread pads and encodes the
        # LSB canvas: PyAV drops the GIL in avcodec_send_frame, numpy in its loops, so the two
        # streams' encodes overlap (docs/RATE_DISTORTION.md, "Speed"). Each stream's
        # frames still go through its own encoder in order, so the bytes are unchanged.
        self._msb_thread = ThreadPoolExecutor(1, thread_name_prefix="msb-encode") if parallel else None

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

    def encode(self, maps: GaussianMaps, timestamp: float | None = None) -> list[bytes]:
        """Encode one frame; return the records completed so far (normally exactly this
        frame's, since every backend runs with zero latency)."""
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
        ranges, key = self._choose_ranges(pos, logs)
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
        }
        if hasattr(self.msb_encoder, "send"):
            # out-of-process encoders (AV1 through ffmpeg): both streams encode in parallel
            self.msb_encoder.send(msb, pts, key)
            self._pad(lsb, m, msb)
            self.lsb_encoder.send(lsb, pts, key)
            self._collect("msb", self.msb_encoder.receive())
            self._collect("lsb", self.lsb_encoder.receive())
            return self._drain()
        msb_job = (self._msb_thread or _Inline()).submit(self.msb_encoder.encode, msb, pts, key)
        try:
            self._pad(lsb, m, msb)
            if self.bitrate and key:
                # the new GOP's LSB budget depends on this keyframe's MSB size: wait for it
                self._collect("msb", msb_job.result())
                self._rebudget(pts, key)
            lsb_packets = self.lsb_encoder.encode(lsb, pts, key)
        finally:
            msb_packets = msb_job.result()  # never leave the MSB encoder busy on an error
        if not (self.bitrate and key):
            self._collect("msb", msb_packets)
            if self.bitrate:
                self._rebudget(pts, key)
        self._collect("lsb", lsb_packets)
        return self._drain()

    def _pad(self, lsb: np.ndarray, mask: np.ndarray, msb: np.ndarray) -> None:
        if self.padding:
            pad_lsb(lsb, mask, inplace=True, block=self.pad_block)  # pack's fresh canvas
        self.last_canvases = (msb, lsb)

    def _lsb_plane_encoder(self, bitrate: int):
        lw, lh = self._lsb_shape
        return make_plane_encoder(self.backend, self.backend.lsb_pix_fmt, lw, lh, self.fps, self.qp == 0 and not bitrate,
                                  self.qp, settings={**self._settings, "overrides": self._lsb_overrides, "bitrate": bitrate})

    def _rebudget(self, pts: int, key: bool) -> None:
        """Bitrate mode: at a keyframe, a new LSB encoder whose target is what the MSB
        stream leaves of the link (its rate over the last GOP; for the first GOP, half its
        keyframe's rate, since lossless P-frames cost much less than the keyframe)."""
        msb_bits = 8 * len(self._pending[pts]["msb"])
        if key:
            if self._msb_gop_bits:
                self._msb_rate = sum(self._msb_gop_bits) / len(self._msb_gop_bits) * self.fps
            else:
                self._msb_rate = 0.5 * msb_bits * self.fps
            self._msb_gop_bits = []
            if self.lsb_encoder is not None:
                self._collect("lsb", self.lsb_encoder.flush())
            self.lsb_encoder = self._lsb_plane_encoder(int(max(0.1 * self.bitrate, self.bitrate - self._msb_rate)))
        self._msb_gop_bits.append(msb_bits)

    def flush(self) -> list[bytes]:
        self._collect("msb", self.msb_encoder.flush())
        if self.lsb_encoder is not None:
            self._collect("lsb", self.lsb_encoder.flush())
        if self._msb_thread is not None:
            self._msb_thread.shutdown()
        out = self._drain()
        if self._pending:
            raise RuntimeError(f"encoder lost frames {sorted(self._pending)}: a stream produced no packet")
        return out

    def _collect(self, stream: str, packets: list[av.Packet]) -> None:
        for p in packets:
            meta = self._pending.get(int(p.pts))
            if meta is None:
                raise RuntimeError(f"{stream} encoder produced a packet for unknown pts {p.pts}")
            if stream in meta:
                raise RuntimeError(f"{stream} encoder produced two packets for frame pts {p.pts} (hidden frames?)")
            if bool(p.is_keyframe) != meta["key"]:
                raise RuntimeError(f"{stream} keyframe flag {p.is_keyframe} differs from the forced {meta['key']} at pts {p.pts}")
            meta[stream] = bytes(p)

    def _drain(self) -> list[bytes]:
        out = []
        for pts in sorted(self._pending):
            meta = self._pending[pts]
            if "msb" not in meta or "lsb" not in meta:
                break
            del self._pending[pts]
            rec = FrameRecord(meta["index"], meta["ts"], meta["key"], meta["ranges"], meta["cameras"], meta["msb"], meta["lsb"])
            out.append(rec.to_bytes())
        return out


def encode_sequence(frames, path, *, progress: bool = True, total: int | None = None, **encoder_kwargs):
    """Encode an iterable of GaussianMaps into a new recording file at ``path``.

    The StreamEncoder takes its shape from the first frame. Returns (header, stats)."""
    from tqdm import tqdm

    from ..format.recording import RecordingWriter

    enc = writer = None
    t0 = time.perf_counter()
    n = 0
    bar = tqdm(total=total, unit="frame", desc="encoding", disable=not progress)
    try:
        for maps in frames:
            if enc is None:
                enc = StreamEncoder(maps.n_views, maps.width, maps.height, **encoder_kwargs)
                writer = RecordingWriter(path, enc.header)
            for rec in enc.encode(maps):
                writer.append(rec)
            n += 1
            bar.update(1)
        if enc is None:
            raise ValueError("no frames to encode")
        for rec in enc.flush():
            writer.append(rec)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    secs = time.perf_counter() - t0
    return enc.header, {"frames": n, "seconds": secs, "fps": n / secs if secs else 0.0,
                        "forced_keyframes": enc.forced_keyframes}
