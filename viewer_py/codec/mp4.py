"""Export a recording to two standard MP4 files plus a JSON-lines metadata file, and back.

The access units are remuxed, never re-encoded: ``msb.mp4`` and ``lsb.mp4`` play in any
player that knows the codec (the pictures are the raw canvases) and ffprobe/ffmpeg read
them; ``frames.jsonl`` carries the stream header (first line) and each frame's metadata.

A recording's sound (docs/FORMAT.md 5.4) goes into ``msb.mp4`` as an Opus track beside the
picture, its packets remuxed too (pts = the packet's capture time minus the first frame's, at
48 kHz; the first packet's negative pts is the encoder's priming, which the muxer turns into
an edit list: ffprobe shows both streams starting at 0), and comes back from it.

Remuxing goes through an elementary-stream file (Annex B for HEVC, IVF for VP9, OBU for
AV1) that FFmpeg's demuxer parses: that gives the MP4 muxer the codec parameters (hvcC,
vpcC) it needs without hand-writing those boxes.
"""
from __future__ import annotations

import json
import struct
import tempfile
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from ..format.quantize import Ranges
from ..format.records import AUDIO_SAMPLE_RATE, AudioRecord, FrameRecord, StreamHeader
from ..format.ladder import LadderError, rung_frame, single_rung_header
from ..format.recording import RecordingError, RecordingReader, RecordingWriter

ES_FORMATS = {"hevc": ("hevc", ".hevc"), "vp9": ("ivf", ".ivf"), "av1": ("obu", ".obu")}


def _write_ivf(path: Path, frames: list[bytes], width: int, height: int, fps: Fraction) -> None:
    with open(path, "wb") as f:
        f.write(struct.pack("<4sHH4sHHIIII", b"DKIF", 0, 32, b"VP90", width, height, fps.numerator, fps.denominator, len(frames), 0))
        for i, data in enumerate(frames):
            f.write(struct.pack("<IQ", len(data), i))
            f.write(data)


def add_opus_track(container, channels: int = 1):
    """An Opus audio stream of ``container`` (an MP4 being written) for :func:`mux_audio`."""
    stream = container.add_stream("libopus", rate=AUDIO_SAMPLE_RATE, layout="mono" if channels == 1 else "stereo")
    stream.time_base = Fraction(1, AUDIO_SAMPLE_RATE)
    return stream


def mux_audio(container, stream, records, t0: float) -> int:
    """Mux audio records' Opus packets into ``stream`` unchanged, each at its capture time
    less ``t0`` (the first frame's: video time 0). Returns the packets written."""
    last = None
    n = 0
    for r in records:
        pts = int(round((r.timestamp - t0) * AUDIO_SAMPLE_RATE))
        if last is not None and pts <= last:
            pts = last + 1  # (re-stamped live sound can overlap by a sample: the muxer wants order)
        pkt = av.Packet(r.packet)
        pkt.stream = stream
        pkt.time_base = stream.time_base
        pkt.pts = pkt.dts = pts
        pkt.duration = r.samples
        container.mux(pkt)
        last = pts
        n += 1
    return n


def read_audio_track(path: str | Path, t0: float) -> list[AudioRecord]:
    """The Opus track of an MP4 as audio records, capture time = ``t0`` + pts (none when the
    file has no Opus track)."""
    with av.open(str(path)) as src:
        streams = [st for st in src.streams.audio if st.codec_context.name == "opus"]
        if not streams:
            return []
        st = streams[0]
        channels = st.codec_context.channels or 1
        out = []
        for p in src.demux(st):
            if not p.size:
                continue
            pts = float(p.pts * p.time_base) if p.pts is not None else 0.0
            samples = int(p.duration * p.time_base * AUDIO_SAMPLE_RATE) if p.duration else 960
            out.append(AudioRecord(len(out), t0 + pts, channels, samples, bytes(p)))
        return out


def _remux_to_mp4(es_path: Path, es_format: str, out_path: Path, fps: Fraction, n: int,
                  audio: list[AudioRecord] | None = None, t0: float = 0.0) -> None:
    with av.open(str(es_path), format=es_format) as src, av.open(str(out_path), "w", format="mp4") as dst:
        ist = src.streams.video[0]
        ost = dst.add_stream_from_template(ist, opaque=True)  # opaque: no decoder needed to remux
        ost.time_base = 1 / fps
        if audio:
            mux_audio(dst, add_opus_track(dst, audio[0].channels), audio, t0)
        for i, pkt in enumerate(p for p in src.demux(ist) if p.size):
            pkt.stream = ost
            pkt.pts = pkt.dts = i
            pkt.duration = 1  # (one frame: the demuxer's duration is in its own time base)
            pkt.time_base = 1 / fps
            dst.mux(pkt)


def export_mp4(recording: str | Path, out_dir: str | Path, progress: bool = True, rung: int = 0) -> dict:
    """Write ``out_dir/msb.mp4``, ``lsb.mp4`` and ``frames.jsonl``. Returns a summary. Of a
    ladder recording, rung ``rung``'s stream, as a one-rung stream's export."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with RecordingReader(recording) as r:
        try:
            h = single_rung_header(r.header, rung)
        except LadderError as e:
            raise RecordingError(f"{recording}: {e}") from None
        fps = Fraction(h.fps).limit_denominator(1001)
        es_format, ext = ES_FORMATS[h.codec]
        msb_units, lsb_units = [], []
        audio = list(r.iter_audio())
        t0 = r[0].timestamp if len(r) else 0.0
        with open(out / "frames.jsonl", "w") as meta:
            meta.write(json.dumps({"header": h.to_json()}) + "\n")
            for rec in tqdm(r, total=len(r), desc="exporting", unit="frame", disable=not progress):
                rec = rung_frame(rec, rung)
                msb_units.append(rec.msb)
                lsb_units.append(rec.lsb)
                meta.write(json.dumps({
                    "frame_index": rec.frame_index, "timestamp": rec.timestamp, "keyframe": rec.keyframe,
                    "ranges": [float(v) for v in rec.ranges.as_array()],
                    "cameras": [[float(v) for v in row] for row in rec.cameras],
                }) + "\n")
    if not msb_units:
        raise ValueError(f"{recording}: holds no frames to export")
    (mh, mw), (lh, lw) = (3 * h.tile_height, h.views * h.tile_width), (5 * h.tile_height, h.views * h.tile_width)
    with tempfile.TemporaryDirectory() as tmp:
        for name, units, (hh, ww) in (("msb", msb_units, (mh, mw)), ("lsb", lsb_units, (lh, lw))):
            es = Path(tmp) / (name + ext)
            if es_format == "ivf":
                _write_ivf(es, units, ww, hh, fps)
            else:
                es.write_bytes(b"".join(units))
            _remux_to_mp4(es, es_format, out / f"{name}.mp4", fps, len(units), audio if name == "msb" else None, t0)
    return {"frames": len(msb_units), "audio_packets": len(audio),
            "files": [str(out / n) for n in ("msb.mp4", "lsb.mp4", "frames.jsonl")]}


def _length_prefixed_to_annexb(sample: bytes, length_size: int = 4) -> bytes:
    """MP4 (hvcC) samples hold NAL units behind big-endian lengths; records hold Annex B.
    Written by hand rather than with FFmpeg's hevc_mp4toannexb filter: that filter also
    prepends the extradata's parameter sets at keyframes, which our streams already carry
    in-band, so the access units would not come back byte-identical."""
    out, off = [], 0
    while off + length_size <= len(sample):
        n = int.from_bytes(sample[off:off + length_size], "big")
        off += length_size
        if n == 0 or off + n > len(sample):
            raise ValueError(f"MP4 sample has a NAL length of {n} past its end: not an export of ours?")
        out.append(b"\x00\x00\x00\x01" + sample[off:off + n])
        off += n
    return b"".join(out)


def _mp4_units(path: Path, codec: str) -> list[bytes]:
    with av.open(str(path)) as src:
        st = src.streams.video[0]
        units = [bytes(p) for p in src.demux(st) if p.size]
        if codec == "hevc":
            extradata = st.codec_context.extradata or b""
            length_size = (extradata[21] & 3) + 1 if len(extradata) > 21 and extradata[0] == 1 else 4
            units = [_length_prefixed_to_annexb(u, length_size) for u in units]
        if codec == "av1":
            # MP4 samples carry no temporal delimiter OBU; records (low-overhead AV1 temporal
            # units) start with one, so put it back.
            units = [u if u.startswith(b"\x12\x00") else b"\x12\x00" + u for u in units]
        return units


def import_mp4(in_dir: str | Path, recording: str | Path) -> dict:
    """Read an export back into a recording (the same frames, metadata and pictures)."""
    d = Path(in_dir)
    for name in ("msb.mp4", "lsb.mp4", "frames.jsonl"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing (an export holds msb.mp4, lsb.mp4 and frames.jsonl)")
    lines = (d / "frames.jsonl").read_text().splitlines()
    try:
        header = StreamHeader.from_json(json.loads(lines[0])["header"])
        metas = [json.loads(line) for line in lines[1:] if line.strip()]
    except (json.JSONDecodeError, KeyError, IndexError) as e:
        raise ValueError(f"{d / 'frames.jsonl'}: not an export's metadata file ({e})") from e
    msb, lsb = _mp4_units(d / "msb.mp4", header.codec), _mp4_units(d / "lsb.mp4", header.codec)
    if not (len(msb) == len(lsb) == len(metas)):
        raise ValueError(f"{d}: {len(msb)} MSB and {len(lsb)} LSB access units for {len(metas)} metadata lines")
    from .audio import AudioInterleaver

    sound = AudioInterleaver(read_audio_track(d / "msb.mp4", float(metas[0]["timestamp"])) if metas else [], header.fps)
    with RecordingWriter(recording, header) as w:
        for m, a, b in zip(metas, msb, lsb):
            for packet in sound.before_frame(float(m["timestamp"])):
                w.append(packet)
            w.append(FrameRecord(int(m["frame_index"]), float(m["timestamp"]), bool(m["keyframe"]),
                                 Ranges.from_array(m["ranges"]), np.asarray(m["cameras"], np.float32), a, b))
        for packet in sound.rest():
            w.append(packet)
    return {"frames": len(metas)}
