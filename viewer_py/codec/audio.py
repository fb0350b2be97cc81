"""Sound beside the picture: audio files in, Opus packets out (audio records, docs/FORMAT.md
5.4), and back to PCM (docs/AUDIO.md).

- :func:`load_audio`: any file PyAV opens (WAV, FLAC, Ogg/Opus, MP3, ...) as float32 PCM at
  48 kHz, resampled with ``av.AudioResampler``; :class:`AudioError` names the file and the
  problem (no audio stream, not a media file, a rate that cannot be resampled).
- :func:`fit_audio`: the PCM trimmed or padded with silence to the picture's length, and a
  sentence saying which and by how much.
- :class:`OpusEncoder`: PCM -> :class:`AudioRecord` s (libopus, 20 ms packets) whose
  timestamps are ``start`` + the packet's position, on the frames' capture clock.
- :class:`OpusDecoder`: audio records -> PCM at 48 kHz, placed by their timestamps.

Timestamps and Opus's encoder delay: libopus starts its first packet ``pre-skip`` samples
(312 at 48 kHz) before the first input sample, and a decoder outputs those priming samples
first. A packet's timestamp here is the capture time of its first *decoded* sample
(``start + pts / 48000``, pts negative for the first packet), so a decoder that plays each
packet's samples from its timestamp (the browser's WebCodecs AudioDecoder, :class:`OpusDecoder`)
puts every input sample back at its own capture time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..format.records import AUDIO_SAMPLE_RATE, AudioRecord

PACKET_SAMPLES = 960  # 20 ms at 48 kHz: Opus's usual frame, and the longest hole a lost packet leaves
DEFAULT_AUDIO_BITRATE = 32000  # bit/s of Opus; records add 40 bytes per packet (16 kbit/s at 20 ms)
MAX_AUDIO_BITRATE = 48000  # so that Opus + record overhead stays within 64 kbit/s per stream


class AudioError(ValueError):
    """An audio input cannot be used; the message names the file and what is wrong."""


def load_audio(path: str | Path, channels: int = 1) -> tuple[np.ndarray, dict]:
    """The first audio stream of ``path`` as float32 PCM (samples, channels) at 48 kHz, and
    {"source_rate", "source_channels", "seconds", "codec"}. Raises AudioError."""
    import av

    path = Path(path)
    if not path.is_file():
        raise AudioError(f"{path}: no such audio file")
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, UnicodeDecodeError) as e:
        raise AudioError(f"{path}: not an audio file PyAV can open ({e})") from None
    with container:
        streams = [s for s in container.streams if s.type == "audio"]
        if not streams:
            kinds = ", ".join(s.type for s in container.streams) or "no streams"
            raise AudioError(f"{path}: not an audio file: it has no audio stream ({kinds})")
        stream = streams[0]
        rate = stream.codec_context.sample_rate or stream.rate
        if not rate or rate < 1000 or rate > 768000:
            raise AudioError(f"{path}: sample rate {rate} Hz cannot be resampled to 48 kHz (1 kHz..768 kHz)")
        layout = "mono" if channels == 1 else "stereo"
        try:
            # s32, not flt: for integer output FFmpeg normalises its downmix matrix (stereo to
            # mono is 0.5 (L + R)); for float it does not (0.707 (L + R)), and a loud stereo
            # file came out above full scale and clipped wherever it is played
            resampler = av.AudioResampler(format="s32", layout=layout, rate=AUDIO_SAMPLE_RATE)
            chunks = []
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    chunks.append(out.to_ndarray().reshape(-1, channels))
            for out in resampler.resample(None):
                chunks.append(out.to_ndarray().reshape(-1, channels))
        except av.FFmpegError as e:
            raise AudioError(f"{path}: cannot decode or resample its audio ({rate} Hz) to 48 kHz: {e}") from None
    pcm = (np.concatenate(chunks) / 2.0**31).astype(np.float32) if chunks else np.zeros((0, channels), np.float32)
    if len(pcm) == 0:
        raise AudioError(f"{path}: the audio stream holds no samples")
    return pcm, {"source_rate": int(rate), "source_channels": int(stream.codec_context.channels or 0),
                 "seconds": len(pcm) / AUDIO_SAMPLE_RATE, "codec": stream.codec_context.name}


def fit_audio(pcm: np.ndarray, seconds: float, name: str = "the audio") -> tuple[np.ndarray, str | None]:
    """``pcm`` (48 kHz) cut or padded with silence at its end to ``seconds``: (pcm, None) when
    it is within one packet (20 ms) of that already, else (pcm, a sentence saying what was
    done, for the user)."""
    want = int(round(seconds * AUDIO_SAMPLE_RATE))
    have = len(pcm)
    if abs(have - want) <= PACKET_SAMPLES:
        return (pcm[:want] if have > want else np.pad(pcm, ((0, want - have), (0, 0)))), None
    if have > want:
        return pcm[:want], (f"{name} is {have / AUDIO_SAMPLE_RATE:.2f} s, longer than the {seconds:.2f} s of frames: "
                            f"trimmed to {seconds:.2f} s")
    return np.pad(pcm, ((0, want - have), (0, 0))), (
        f"{name} is {have / AUDIO_SAMPLE_RATE:.2f} s, shorter than the {seconds:.2f} s of frames: "
        f"padded with {(want - have) / AUDIO_SAMPLE_RATE:.2f} s of silence")


class OpusEncoder:
    """Float32 PCM at 48 kHz (any number of samples per call) -> audio records, 20 ms each,
    the first sample of :meth:`encode`'s first call captured at ``start`` (seconds, the
    frames' clock)."""

    def __init__(self, start: float = 0.0, channels: int = 1, bitrate: int = DEFAULT_AUDIO_BITRATE):
        import av

        if not 6000 <= bitrate <= MAX_AUDIO_BITRATE:
            raise AudioError(f"audio bitrate {bitrate} bit/s outside 6000..{MAX_AUDIO_BITRATE} "
                             "(the stream's audio must stay within 64 kbit/s, records included)")
        if channels not in (1, 2):
            raise AudioError(f"{channels} audio channels: 1 or 2")
        self.start = float(start)
        self.channels = channels
        ctx = av.CodecContext.create("libopus", "w")
        ctx.sample_rate = AUDIO_SAMPLE_RATE
        ctx.layout = "mono" if channels == 1 else "stereo"
        ctx.format = "flt"
        ctx.bit_rate = bitrate
        ctx.options = {"application": "audio", "frame_duration": "20", "vbr": "constrained"}  # (unconstrained VBR spends 1.4x the target on pure tones)
        ctx.open()
        self._ctx = ctx
        self._buf = np.zeros((0, channels), np.float32)
        self._pts = 0  # samples given to the encoder
        self.packets = 0

    def encode(self, pcm: np.ndarray) -> list[AudioRecord]:
        pcm = np.asarray(pcm, np.float32).reshape(-1, self.channels)
        self._buf = np.concatenate([self._buf, pcm])
        out = []
        while len(self._buf) >= PACKET_SAMPLES:
            out += self._frame(self._buf[:PACKET_SAMPLES])
            self._buf = self._buf[PACKET_SAMPLES:]
        return out

    def flush(self) -> list[AudioRecord]:
        """The rest (padded with silence to a whole packet) and the encoder's delayed packets."""
        out = []
        if len(self._buf):
            out += self._frame(np.pad(self._buf, ((0, PACKET_SAMPLES - len(self._buf)), (0, 0))))
            self._buf = self._buf[:0]
        return out + self._records(self._ctx.encode(None))

    def _frame(self, block: np.ndarray) -> list[AudioRecord]:
        import av

        frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(block.reshape(1, -1)), format="flt",
                                           layout=self._ctx.layout.name)
        frame.sample_rate = AUDIO_SAMPLE_RATE
        frame.pts = self._pts
        self._pts += len(block)
        return self._records(self._ctx.encode(frame))

    def _records(self, packets) -> list[AudioRecord]:
        out = []
        for p in packets:
            data = bytes(p)
            if not data:
                continue
            out.append(AudioRecord(self.packets, self.start + p.pts / AUDIO_SAMPLE_RATE, self.channels,
                                   int(p.duration or PACKET_SAMPLES), data))
            self.packets += 1
        return out


def encode_pcm(pcm: np.ndarray, start: float = 0.0, bitrate: int = DEFAULT_AUDIO_BITRATE) -> list[AudioRecord]:
    """All of ``pcm`` (float32 (samples, channels) at 48 kHz) as audio records from ``start``."""
    enc = OpusEncoder(start, pcm.shape[1] if pcm.ndim == 2 else 1, bitrate)
    return enc.encode(pcm) + enc.flush()


class OpusDecoder:
    """Audio records -> float32 PCM at 48 kHz. :meth:`decode` gives each packet's samples
    with the capture time of its first one; :func:`decode_to_timeline` lays them out."""

    def __init__(self, channels: int = 1):
        import av

        self.channels = channels
        ctx = av.CodecContext.create("opus", "r")
        ctx.sample_rate = AUDIO_SAMPLE_RATE
        ctx.layout = "mono" if channels == 1 else "stereo"
        self._ctx = ctx
        self.errors = 0

    def decode(self, rec: AudioRecord) -> tuple[float, np.ndarray]:
        """(timestamp, samples (n, channels)); a packet that does not decode gives silence of
        its duration (counted in ``errors``), so the timeline keeps its length."""
        import av

        packet = av.Packet(rec.packet)
        try:
            frames = self._ctx.decode(packet)
        except av.FFmpegError:
            self.errors += 1
            return rec.timestamp, np.zeros((rec.samples, self.channels), np.float32)
        parts = [f.to_ndarray().T.reshape(-1, self.channels) if f.format.is_planar
                 else f.to_ndarray().reshape(-1, self.channels) for f in frames]
        pcm = np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, self.channels), np.float32)
        return rec.timestamp, pcm


@dataclass
class Timeline:
    """Decoded audio laid out from ``start`` (seconds, the frames' clock) at 48 kHz."""

    start: float
    pcm: np.ndarray  # float32 (samples, channels)

    @property
    def seconds(self) -> float:
        return len(self.pcm) / AUDIO_SAMPLE_RATE


def decode_to_timeline(records, start: float | None = None, channels: int = 1) -> Timeline:
    """Decode ``records`` (AudioRecords in order) and place each packet's samples at its
    timestamp from ``start`` (default: the first packet's timestamp). Samples before
    ``start`` are cut (the encoder's priming); holes between packets stay silent."""
    records = list(records)
    if not records:
        return Timeline(start or 0.0, np.zeros((0, channels), np.float32))
    dec = OpusDecoder(channels)
    t0 = records[0].timestamp if start is None else start
    pieces = [dec.decode(r) for r in records]
    end = max(math.ceil((ts - t0) * AUDIO_SAMPLE_RATE) + len(p) for ts, p in pieces)
    out = np.zeros((max(end, 0), channels), np.float32)
    for ts, p in pieces:
        at = int(round((ts - t0) * AUDIO_SAMPLE_RATE))
        if at < 0:
            p, at = p[-at:], 0
        out[at:at + len(p)] = p[:max(0, len(out) - at)]
    return Timeline(t0, out)


def audio_header_extra(channels: int = 1, bitrate: int = DEFAULT_AUDIO_BITRATE) -> dict:
    """The header's ``extra.audio`` (docs/FORMAT.md 4): what a viewer configures its decoder
    with before the first packet."""
    return {"codec": "opus", "sample_rate": AUDIO_SAMPLE_RATE, "channels": channels, "bitrate": bitrate}


class AudioInterleaver:
    """Audio records in the order a recording stores them: before frame ``i`` (captured at
    ``t_i``), every packet that starts before ``t_i + 1/fps`` (the sound shown with it), so a
    player sending the audio stored before a frame with it sends each packet a little ahead
    of its time (FORMAT.md 6)."""

    def __init__(self, records, fps: float):
        self._pending = list(records)
        self._period = 1.0 / fps
        self._i = 0

    def before_frame(self, ts: float) -> list[AudioRecord]:
        j = self._i
        while j < len(self._pending) and self._pending[j].timestamp < ts + self._period - 1e-9:
            j += 1
        out, self._i = self._pending[self._i:j], j
        return out

    def rest(self) -> list[AudioRecord]:
        out, self._i = self._pending[self._i:], len(self._pending)
        return out


def add_audio(path: str | Path, pcm: np.ndarray, bitrate: int = DEFAULT_AUDIO_BITRATE,
              name: str = "the audio") -> dict:
    """Rewrite the recording ``path`` with ``pcm`` (48 kHz) as its sound track: the header
    gains ``extra.audio``, audio records go between the frames (AudioInterleaver) and any
    audio it held is replaced. The sound starts with the first frame: sample ``s`` is
    captured at ``t_0 + s / 48000``, ``t_0`` the first frame's timestamp; frames whose
    timestamps do not advance (maps saved without one) are re-stamped ``t_0 + i / fps`` so
    picture and sound share a clock. The PCM is fitted to the frames' length first
    (:func:`fit_audio`). Returns {"packets", "seconds", "note", "kbit_per_s"}."""
    import os

    from ..format.recording import RecordingReader, RecordingWriter, index_path
    from ..format.records import retimestamp

    path = Path(path)
    with RecordingReader(path) as r:
        n, fps = len(r), float(r.header.fps)
        if n == 0:
            raise AudioError(f"{path}: no frames to put sound beside")
        header = r.header
        ts = [float(r[i].timestamp) for i in range(n)]
        advancing = all(b > a for a, b in zip(ts, ts[1:]))
        t0 = ts[0]
        if not advancing:
            ts = [t0 + i / fps for i in range(n)]
        pcm, note = fit_audio(pcm, n / fps, name)
        records = encode_pcm(pcm, start=t0, bitrate=bitrate)
        channels = records[0].channels if records else 1
        header = type(header).from_json({**header.to_json(), "extra": {
            **(header.extra or {}), "audio": audio_header_extra(channels, bitrate)}})
        tmp = path.with_name(f".{path.name}.{os.getpid()}.audio.tmp")
        for q in (tmp, index_path(tmp)):
            q.unlink(missing_ok=True)
        audio = AudioInterleaver(records, fps)
        try:
            with RecordingWriter(tmp, header, fsync_keyframes=False) as w:
                for i in range(n):
                    for a in audio.before_frame(ts[i]):
                        w.append(a)
                    raw = r.raw_at(i)
                    w.append(raw if advancing else retimestamp(raw, ts[i]))
                for a in audio.rest():
                    w.append(a)
        except BaseException:
            for q in (tmp, index_path(tmp)):
                q.unlink(missing_ok=True)
            raise
    os.replace(index_path(tmp), index_path(path))
    os.replace(tmp, path)
    bits = 8 * sum(len(a.to_bytes()) for a in records)
    return {"packets": len(records), "seconds": len(pcm) / AUDIO_SAMPLE_RATE, "note": note,
            "kbit_per_s": bits / max(n / fps, 1e-9) / 1000, "restamped": not advancing}


RESYNC_S = 0.04  # a re-stamping source that drifts further than this from its audio moves the audio


class SteadyShift:
    """The offset a re-stamping source (a recording replayed live: frames get their send
    time) adds to the audio's timestamps. Frames are re-stamped with the send time, which
    jitters by a few ms; shifting each frame's audio by that frame's own offset would jitter
    the packets against each other (overlaps and holes in the sound). This keeps one offset
    and moves it only when the frames drift further than ``RESYNC_S`` from it (a stall, a
    loop, a seek), so the sound stays continuous and within ``RESYNC_S`` of the picture."""

    def __init__(self, tolerance: float = RESYNC_S):
        self.tolerance = tolerance
        self.offset: float | None = None

    def __call__(self, new_ts: float, stored_ts: float) -> float:
        d = new_ts - stored_ts
        if self.offset is None or abs(d - self.offset) > self.tolerance:
            self.offset = d
        return self.offset
