"""Audio (docs/FORMAT.md 5.4, docs/AUDIO.md): audio records on the frames' clock, in the
stream and in recordings, skipped by whatever plays only the picture."""
import dataclasses
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from tests.support.records import frame, header
from viewer_py.codec.audio import AudioInterleaver, decode_to_timeline, encode_pcm
from viewer_py.format.recording import RecordingReader, RecordingWriter, index_path
from viewer_py.format.records import (
    AUDIO_FIXED, KIND_AUDIO, AudioRecord, MalformedRecord, envelope, parse_record, peek, shift_timestamp,
)

FPS = 10.0


def tone(seconds: float, hz: float = 440.0, click_at: float | None = None) -> np.ndarray:
    t = np.arange(int(seconds * 48000)) / 48000
    pcm = (0.2 * np.sin(2 * np.pi * hz * t)).astype(np.float32)[:, None]
    if click_at is not None:
        i = int(click_at * 48000)
        pcm[i:i + 48] = 0.9
    return pcm


def test_audio_record_round_trip_and_peek():
    rec = AudioRecord(7, 12.5, 1, 960, b"\xfc" + b"x" * 40)
    data = rec.to_bytes()
    back, used = parse_record(data)
    assert used == len(data) and back == rec and back.duration == 0.02
    meta = peek(data)
    assert meta.kind == KIND_AUDIO and meta.is_audio and not meta.is_frame and not meta.keyframe
    assert (meta.frame_index, meta.timestamp, meta.n_views) == (7, 12.5, 1)
    moved, _ = parse_record(shift_timestamp(data, 2.0))
    assert moved.timestamp == 14.5 and moved.packet == rec.packet


@pytest.mark.parametrize("fields, match", [
    ((1, 0.0, 0, 960, b"x"), "channels"),
    ((1, 0.0, 3, 960, b"x"), "channels"),
    ((1, 0.0, 1, 0, b"x"), "samples"),
    ((1, 0.0, 1, 6000, b"x"), "samples"),
    ((1, 0.0, 1, 960, b""), "bytes of Opus"),
    ((1, float("nan"), 1, 960, b"x"), "not finite"),
])
def test_malformed_audio_records_are_refused(fields, match):
    with pytest.raises(MalformedRecord, match=match):
        AudioRecord(*fields).to_bytes()


def test_opus_packets_keep_their_capture_times():
    """A click at 0.5 s of input decodes at 0.5 s of the timeline (the encoder's priming
    included in the first packet's timestamp), and the rate stays within 64 kbit/s."""
    recs = encode_pcm(tone(1.0, click_at=0.5), start=100.0)
    assert recs[0].timestamp < 100.0 < recs[1].timestamp  # the first packet starts with the priming
    tl = decode_to_timeline(recs, start=100.0)
    at = np.argmax(np.abs(tl.pcm[:, 0])) / 48000
    assert abs(at - 0.5) < 0.003, at
    wire_bits = 8 * sum(len(r.to_bytes()) for r in recs)
    assert wire_bits / 1.0 <= 64000


def write_with_audio(path, n=10, gop=4):
    audio = AudioInterleaver(encode_pcm(tone(n / FPS), start=0.0), FPS)
    with RecordingWriter(path, header()) as w:
        for i in range(n):
            for a in audio.before_frame(i / FPS):
                w.append(a)
            w.append(dataclasses.replace(frame(i, key=i % gop == 0), timestamp=i / FPS))
        for a in audio.rest():
            w.append(a)
    return path


def test_recording_with_audio_keeps_its_index_and_plays_the_frames_as_before(tmp_path):
    p = write_with_audio(tmp_path / "a.t360")
    for attempt in ("index file", "rebuilt"):
        with RecordingReader(p) as r:
            assert r.index_report.rebuilds == (0 if attempt == "index file" else 1)
            assert len(r) == 10 and r.report.clean and list(r.frame_indices) == list(range(10))
            assert list(r.positions_after_gaps) == []  # audio between rows is no gap
            assert [r[i].frame_index for i in range(10)] == list(range(10))
            before = [[parse_record(a)[0] for a in r.audio_before(i)] for i in range(11)]
            # the audio stored before frame i covers [t_i, t_i + 1/fps)
            for i in range(10):
                assert before[i] and all(a.timestamp < (i + 1) / FPS for a in before[i])
                assert all(a.timestamp >= (i - 0.5) / FPS for a in before[i][1:])
            got = list(r.iter_audio())
            assert [a.packet_index for a in got] == list(range(len(got))) and got[-1].timestamp >= 0.95
        os.remove(index_path(p))


def test_a_damaged_audio_record_costs_only_itself(tmp_path):
    p = write_with_audio(tmp_path / "a.t360")
    with RecordingReader(p) as r:
        a, _ = r._gap_before(3)
        n_before = len(r.audio_before(3))
    with open(p, "r+b") as f:
        f.seek(a + 30)  # inside the first audio record's payload before frame 3
        b = f.read(1)
        f.seek(a + 30)
        f.write(bytes([b[0] ^ 0xFF]))
    os.remove(index_path(p))
    with RecordingReader(p) as r:
        assert len(r) == 10 and len(r.report.damaged) == 1
        assert len(r.audio_before(3)) == n_before - 1
        assert list(r.positions_after_gaps) == [3]  # (damaged bytes before frame 3: resume at a keyframe)


def test_old_recordings_have_no_audio(tmp_path):
    p = tmp_path / "old.t360"
    with RecordingWriter(p, header()) as w:
        for i in range(5):
            w.append(frame(i, key=i == 0))
    with RecordingReader(p) as r:
        assert [r.audio_before(i) for i in range(6)] == [[]] * 6 and list(r.iter_audio()) == []


@pytest.mark.skipif(shutil.which("node") is None, reason="node not installed")
def test_the_browser_parser_reads_audio_records():
    rec = AudioRecord(3, 1.25, 1, 960, bytes(range(50)))
    bad = envelope(KIND_AUDIO, AUDIO_FIXED.pack(3, 0, 1.25, 0, 0, 960) + b"x")  # 0 channels, a sound CRC
    script = """
    import { parseRecord } from "./web/transport/records.js";
    const hex = (s) => Uint8Array.from(s.match(/../g), (h) => parseInt(h, 16));
    const { record } = parseRecord(hex(process.argv[1]));
    let refused = "";
    try { parseRecord(hex(process.argv[2])); } catch (e) { refused = e.name; }
    console.log(JSON.stringify({ kind: record.kind, packetIndex: record.packetIndex, timestamp: record.timestamp,
      channels: record.channels, samples: record.samples, n: record.packet.length, first: record.packet[1], refused }));
    """
    out = subprocess.run(["node", "--input-type=module", "-e", script, rec.to_bytes().hex(), bad.hex()],
                         capture_output=True, text=True, timeout=30, cwd=os.getcwd(), check=True).stdout
    got = json.loads(out)
    assert got == {"kind": "audio", "packetIndex": 3, "timestamp": 1.25, "channels": 1, "samples": 960, "n": 50,
                   "first": 1, "refused": "MalformedRecord"}
