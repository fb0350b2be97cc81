"""Per-codec settings: which encoder, which pixel formats, which options (docs/FORMAT.md
section 7). One place to look when a codec behaves differently.

Every backend obeys the same rules so the MSB and LSB streams stay paired:
no B-frames / hidden frames (one packet per frame), zero-latency settings, keyframes only
where the stream encoder forces them (the encoder's own keyframe interval is disabled), the
frame index as the timestamp of both streams.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import av

log = logging.getLogger(__name__)

# Keyframes are forced by StreamEncoder at GOP starts (and where ranges must change); the
# encoders' own interval is set beyond any stream so they never add one of their own.
NO_AUTO_KEYFRAMES = 1 << 30

PRESETS = ("live", "offline")
TUNINGS = ("data", "legacy")
# Speed settings per preset (docs/RATE_DISTORTION.md has the measurements behind them).
X265_PRESETS = {"live": "ultrafast", "offline": "medium"}
VP9_CPU_USED = {"live": "8", "offline": "2"}
AV1_CPU_USED = {"live": "6", "offline": "4"}  # 6: libaom's fastest speed in "good" usage
# x265 speed-ups that change no decision (the same bytes, checked: tests/test_codec.py):
# splitrd-skip stops the intra split analysis of a CU as soon as its sub-CUs' summed RD cost
# passes the unsplit CU's. The keyframe's intra search at 8x8 over the whole (mostly empty)
# canvas was 1.87 CPU-s per default-profile keyframe, 1.10 with it; P-frames unchanged.
X265_EXACT_SPEEDUPS = ["splitrd-skip=1"]
# x265 for data, not eyes (docs/RATE_DISTORTION.md has the measurements): no psycho-visual
# rate-distortion or adaptive quantization (they spend bits where eyes look, on canvases no
# eye sees); transform trees 3 levels deep for intra (ultrafast: 1): sharp texture and
# silhouettes code in small transforms (fewer bits and specks); 8x8 smallest CUs instead of
# ultrafast's 16x16 (-9% LSB bits, +0.4 dB; x265 medium has them already); the second and
# third planes 2 QP finer than the first (cbqpoffs/crqpoffs -2: the render weighs them more;
# +0.6 to +0.8 points of BD-rate). The keyframe QP: see keyframe_qp_offset.
X265_DATA_TUNING = ["psy-rd=0", "psy-rdoq=0", "aq-mode=0", "pbratio=1", "tu-intra-depth=3", "min-cu-size=8",
                    "cbqpoffs=-2", "crqpoffs=-2", *X265_EXACT_SPEEDUPS]
# Inter transforms per preset. Live: 16x16 down to 4x4 (max-tu-size 16, two levels): x265
# weighs every transform size of every skipped block of the empty canvas, so 32x32 with three
# levels cost about 0.04 CPU-s more per P-frame; offline: 32x32 down to 4x4 (three levels).
X265_INTER_TRANSFORMS = {"live": ["tu-inter-depth=2", "max-tu-size=16"], "offline": ["tu-inter-depth=3"]}


def keyframe_qp_offset(qp: int) -> float:
    """How many QP steps the keyframe is coded above the P-frames (x265 ``ipratio`` =
    2^(-offset/6); x265 rounds the keyframe's QP to an integer). x265's default ipratio 1.4
    puts it 3 below; P-frames also inherit their reference's error, so the keyframe rendered
    up to 4 dB better and quality pulsed once per GOP. 3 above flattens it from QP 30 up; the
    P-frames' inherited error weighs more at low QPs, so the offset grows to 4 below QP 26
    (with 8x8 inter transforms, 5 at QP 20-22 over-corrected: the keyframe 1.1 dB below the
    P-frames; 4 gives 0.1 dB)."""
    return 3.0 + min(max(0, 30 - qp), 6) / 5.0


# The lossless MSB stream: ultrafast's 16x16 smallest CU and rd level 2 cost 40% more bits
# than 8x8 CUs with rd level 3, for 0.05 CPU-s per default-profile frame; offline adds
# rectangular/asymmetric partitions and more references to x265's medium preset.
X265_LOSSLESS_TUNING = {"live": ["min-cu-size=8", "rd=3", *X265_EXACT_SPEEDUPS],
                       "offline": ["rect=1", "amp=1", "ref=4", "subme=3", *X265_EXACT_SPEEDUPS]}


@dataclass(frozen=True)
class Backend:
    codec: str  # "hevc" | "vp9" | "av1"
    encoder: str  # PyAV/FFmpeg encoder name
    decoder: str  # PyAV/FFmpeg decoder name
    msb_pix_fmt: str  # lossless plane (the MSB canvas as luma)
    lsb_pix_fmt: str  # 4:4:4, the three LSB channels as the three planes

    def codec_strings(self, width: int, height: int, fps: float = 30.0) -> dict:
        """WebCodecs codec strings for the two streams (``width`` x ``height``: the MSB canvas)."""
        if self.codec == "vp9":
            # vp09.PP.LL.DD[.CC]: profile 0 (4:2:0) for MSB, profile 1 with 4:4:4 (CC=03) for LSB
            return {"msb": "vp09.00.41.08", "lsb": "vp09.01.41.08.03"}
        if self.codec == "av1":
            # av01.P.LLT.DD: profile 0 (main, 4:2:0) for MSB, 1 (high, 4:4:4) for LSB; the level
            # is the smallest that holds each canvas (the LSB canvas is 5/3 as tall as the MSB's).
            from .av1_ffmpeg import codec_string
            return {"msb": codec_string(0, width, height, fps), "lsb": codec_string(1, width, height * 5 // 3, fps)}
        # HEVC: MSB is 4:0:0 and LSB 4:4:4, both need the Range Extensions profile (4).
        return {"msb": "hev1.4.10.L186.B0", "lsb": "hev1.4.10.L186.B0"}

    def options(self, lossless: bool, qp: int, fps: float, preset: str = "live", tuning: str = "data",
                overrides: dict | None = None, bitrate: int = 0) -> dict:
        """Encoder options. ``preset``: "live" (the fastest setting) or "offline" (slower,
        fewer bits; docs/RATE_DISTORTION.md). ``tuning``: "data" (psycho-visual tools and
        adaptive quantization off, I and P frames at the same QP) or "legacy" (the settings
        before docs/RATE_DISTORTION.md, kept to measure against). ``overrides``: extra
        encoder parameters (x265-params for libx265, options otherwise), for benchmarks.
        ``bitrate`` (bit/s, lossy only): average-bitrate mode with a one-frame VBV buffer
        instead of constant QP."""
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        if tuning not in TUNINGS:
            raise ValueError(f"unknown tuning {tuning!r}; choose one of {', '.join(TUNINGS)}")
        overrides = dict(overrides or {})
        if self.encoder == "libx265":
            params = [
                "bframes=0", f"keyint={NO_AUTO_KEYFRAMES}", "min-keyint=1", "scenecut=0",
                "open-gop=0", "repeat-headers=1", "rc-lookahead=0", "frame-threads=1",
                "info=0", "log-level=error", "annexb=1", "aud=0",
            ]
            if lossless:
                params.append("lossless=1")
            elif bitrate:
                kbit = max(1, bitrate // 1000)
                # VBV of one frame's share: no frame bursts past the link's rate
                params.append(f"bitrate={kbit}:vbv-maxrate={kbit}:vbv-bufsize={max(1, int(kbit / fps))}:cbqpoffs=0:crqpoffs=0")
            else:
                params.append(f"qp={qp}:cbqpoffs=0:crqpoffs=0")
            if tuning == "data":
                params += X265_LOSSLESS_TUNING[preset] if lossless else X265_DATA_TUNING + X265_INTER_TRANSFORMS[preset]
                if not lossless:
                    params.append(f"ipratio={2 ** (-keyframe_qp_offset(qp) / 6):.4f}")
            params += [f"{k}={v}" for k, v in overrides.items()]
            return {"preset": X265_PRESETS[preset], "tune": "zerolatency", "x265-params": ":".join(params),
                    "forced-idr": "1"}
        if self.encoder == "hevc_nvenc":
            opts = {"preset": "p1" if preset == "live" else "p5", "tune": "ull" if not lossless else "lossless",
                    "zerolatency": "1", "bf": "0", "forced-idr": "1", "g": str(NO_AUTO_KEYFRAMES)}
            if not lossless:
                if bitrate:
                    opts.update({"rc": "cbr", "b": str(bitrate), "maxrate": str(bitrate), "bufsize": str(int(bitrate / fps))})
                else:
                    opts.update({"rc": "constqp", "qp": str(qp)})
            opts.update(overrides)
            return opts
        if self.encoder == "libvpx-vp9":
            opts = {"deadline": "realtime" if preset == "live" else "good", "cpu-used": VP9_CPU_USED[preset],
                    "lag-in-frames": "0", "auto-alt-ref": "0", "row-mt": "1", "error-resilient": "0",
                    "g": str(NO_AUTO_KEYFRAMES)}
            if lossless:
                opts["lossless"] = "1"
            elif bitrate:
                # CBR (minrate = maxrate = target) with a one-frame buffer
                opts.update({"b": str(bitrate), "maxrate": str(bitrate), "minrate": str(bitrate), "bufsize": str(int(bitrate / fps))})
            else:
                # VP9's quantizer scale is 0..63; the stream's "QP" is used on that scale.
                opts.update({"qmin": str(qp), "qmax": str(qp), "crf": str(qp), "b": "0"})
            if tuning == "data" and not lossless:
                opts.update({"aq-mode": "0", "tune": "psnr"})
            opts.update(overrides)
            return opts
        if self.encoder == "libaom-av1":
            # ffmpeg command-line options (viewer_py/codec/av1_ffmpeg.py runs ffmpeg). One-pass
            # "good" usage without look-ahead: no alt-ref/hidden frames, one temporal unit per
            # frame, out before the next frame goes in. Not "realtime" usage: libaom 3.6
            # (Debian 12) realtime, at every speed, skips the residual of blocks whose source
            # changed little ("zero-mv skip on low source SAD"), which breaks lossless and
            # leaves thousands of wrong bytes (errors up to 255) per lossy 4:4:4 frame of these
            # canvases; tests/test_codec_av1.py would catch a return of that.
            opts = {"usage": "good", "cpu-used": AV1_CPU_USED[preset], "lag-in-frames": "0", "auto-alt-ref": "0",
                    "row-mt": "1", "g": str(NO_AUTO_KEYFRAMES), "aq-mode": "0"}
            if lossless:
                opts["aom-params"] = "lossless=1"
            elif bitrate:
                opts.update({"b:v": str(bitrate), "maxrate": str(bitrate), "bufsize": str(int(bitrate / fps))})
            else:
                # libaom's quantizer scale is 0..63 (like VP9's); the stream's "QP" is used on that
                # scale, pinned (qmin = qmax) in constant-quality mode, no adaptive quantization.
                opts.update({"qmin": str(qp), "qmax": str(qp), "crf": str(qp), "b:v": "0"})
            if tuning == "data" and not lossless:
                opts["tune"] = "psnr"
            opts.update(overrides)
            return opts
        raise ValueError(f"no options for encoder {self.encoder}")


CODECS = ("hevc", "vp9", "av1")


class EncoderUnavailable(ValueError):
    """The codec's encoder is missing on this machine (the message says how to install it)."""


@functools.lru_cache(maxsize=None)
def nvenc_available() -> bool:
    """hevc_nvenc is listed by FFmpeg builds that have it, but only works with an NVIDIA
    driver present: try to open it on a tiny frame."""
    if "hevc_nvenc" not in av.codecs_available:
        return False
    try:
        ctx = av.CodecContext.create("hevc_nvenc", "w")
        ctx.width, ctx.height, ctx.pix_fmt = 256, 256, "yuv420p"
        from fractions import Fraction
        ctx.time_base = Fraction(1, 30)
        ctx.open()
        return True
    except Exception as e:  # noqa: BLE001 - any failure means "not usable here"
        log.debug("hevc_nvenc not usable: %s", e)
        return False


def select_backend(codec: str, hardware: str = "auto") -> Backend:
    """The backend for ``codec``. ``hardware``: "auto" (NVENC when usable), "never", "require"."""
    if codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; choose one of {', '.join(CODECS)}")
    if codec == "hevc":
        if hardware != "never" and nvenc_available():
            log.info("encoder: hevc_nvenc (NVIDIA hardware)")
            # NVENC has no 4:0:0: the MSB canvas travels as the luma of a 4:4:4 frame.
            return Backend("hevc", "hevc_nvenc", "hevc", "yuv444p", "yuv444p")
        if hardware == "require":
            raise RuntimeError("hevc_nvenc was required but is not usable on this machine (no NVIDIA driver?)")
        log.info("encoder: libx265 (CPU)")
        return Backend("hevc", "libx265", "hevc", "gray", "yuv444p")
    if codec == "vp9":
        # Browsers' VP9 profile 0 is the most widely decodable lossless luma carrier.
        return Backend("vp9", "libvpx-vp9", "vp9", "yuv420p", "yuv444p")
    # AV1: PyAV's FFmpeg has only SVT-AV1 (4:2:0, no lossless), so the ffmpeg command-line
    # tool's libaom-av1 runs as a subprocess (av1_ffmpeg.py). MSB as luma of yuv420p (main
    # profile, the most widely decodable lossless carrier), LSB yuv444p (high profile).
    from .av1_ffmpeg import ENCODER, unavailable_reason
    reason = unavailable_reason()
    if reason is not None:
        raise EncoderUnavailable(reason)
    return Backend("av1", ENCODER, "libdav1d", "yuv420p", "yuv444p")
