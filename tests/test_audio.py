"""Audio (docs/FORMAT.md 5.4, docs/AUDIO.md): audio records on the frames' clock, in the
stream and in recordings, skipped by whatever plays only the picture."""
import asyncio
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


# ---- the hub: audio has a path of its own ------------------------------------------------------
def audio_bytes(i: int, ts: float) -> bytes:
    return AudioRecord(i, ts, 1, 960, b"\xfc" + bytes([i % 256]) * 20).to_bytes()


def drain(viewer) -> list:
    out = []
    while viewer.queue or viewer.audio:
        out.append(asyncio.run(viewer.get()))
    return out


def test_a_skipping_viewer_keeps_its_audio_and_a_late_joiner_gets_sound_at_once():
    from server.hub import Stream
    from tests.support.servers import fake_frame, fake_header

    s = Stream("a", fake_header(gop=10), "ingest", queue_frames=5)
    v = s.subscribe(maxsize=5)
    t = 100.0
    for i in range(30):  # nobody reads: the queue overflows and the viewer skips to keyframes
        data = fake_frame(i, gop=10)
        s.publish(data, peek(data))
        a = audio_bytes(i, t + i / 30)
        s.publish_audio(a, peek(a))
    assert v.overflows >= 1 and v.dropped > 0
    items = drain(v)
    sound = [x for x in items if x.kind == "audio"]
    assert [x.frame_index for x in sound] == list(range(30))  # every packet, in order, none dropped
    assert items[0].kind == "header" and items[1].kind == "audio"  # the header first, then sound before frames
    late = s.subscribe()
    got = drain(late)
    late_sound = [x.capture_ts for x in got if x.kind == "audio"]
    assert late_sound and late_sound[-1] == t + 29 / 30 and late_sound[-1] - late_sound[0] <= 1.0  # the last second
    assert got[0].kind == "header"


def test_audio_survives_a_rung_switch_and_a_latency_skip():
    """A ladder viewer stepping down a rung at a keyframe and a viewer over its latency
    budget lose frames (or change rung), never sound."""
    from server.adaptation import RungController
    from server.hub import Stream
    from viewer_py.format.records import LadderRecord, StreamHeader
    from tests.support.records import RANGES

    def ladder_header(n):
        return StreamHeader(codec="hevc", views=2, tile_width=64, tile_height=64, fps=30, gop=4,
                            extra={"ladder": [{"lsb_qp": 24 + 8 * r} for r in range(n)]})

    def ladder_record(i, n=3):
        cams = np.zeros((2, 9), np.float32)
        cams[:, 0] = 1
        return LadderRecord(i, 1000.0 + i / 30, i % 4 == 0, RANGES, cams, b"M%d" % i,
                            [b"L%d-%d" % (i, r) for r in range(n)]).to_bytes()

    class StepDown(RungController):
        def decide(self, now, queue_delay_s=None):
            self.rung = 2
            return 2

    s = Stream("b", ladder_header(3), "ingest")
    switcher = s.subscribe(controller=StepDown(3, lambda: [0.0] * 3, start_rung=0))
    late = s.subscribe(budget_s=0.0)  # every frame finds the oldest queued one late: skip, skip, skip
    for i in range(12):
        data = ladder_record(i)
        s.publish(data, parse_record(data)[0])
        a = audio_bytes(i, 1000.0 + i / 30)
        s.publish_audio(a, peek(a))
    assert switcher.rung == 2 and switcher.rung_switches == 1 and late.overflows > 0
    for v in (switcher, late):
        assert [x.frame_index for x in drain(v) if x.kind == "audio"] == list(range(12))


# ---- the command line: encode / push --audio ----------------------------------------------------
def write_wav(path, seconds: float, rate: int = 44100, channels: int = 2, click_at: float | None = None):
    """A 16-bit WAV (Python's wave module) of a 330 Hz tone, with a 1 ms click at ``click_at`` s."""
    import wave

    t = np.arange(int(seconds * rate)) / rate
    x = (0.3 * np.sin(2 * np.pi * 330 * t) * 32767).astype(np.int16)
    if click_at is not None:
        i = int(round(click_at * rate))
        x[i:i + max(1, rate // 1000)] = int(0.9 * 32767)
    with wave.open(str(path), "wb") as w:
        w.setnchannels(channels)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(np.repeat(x[:, None], channels, 1).tobytes())
    return path


def write_audio_file(path, pcm: np.ndarray, rate: int, codec: str, *, container: str | None = None,
                     bitrate: int | None = None, block: int = 960):
    """``pcm`` (float32 mono, samples x 1, at ``rate``) as an audio file through PyAV's
    ``codec`` encoder, in blocks of ``block`` samples."""
    import av

    with av.open(str(path), "w", format=container) as out:
        s = out.add_stream(codec, rate=rate, layout="mono")
        if bitrate is not None:
            s.bit_rate = bitrate
        fmt = "s16" if codec == "flac" else "flt"
        data = (pcm[:, 0] * 32767).astype(np.int16) if fmt == "s16" else pcm[:, 0].astype(np.float32)
        for k in range(0, len(data), block):
            f = av.AudioFrame.from_ndarray(np.ascontiguousarray(data[k:k + block][None]), format=fmt, layout="mono")
            f.sample_rate, f.pts = rate, k
            for p in s.encode(f):
                out.mux(p)
        for p in s.encode(None):
            out.mux(p)
    return path


def write_flac(path, seconds: float, rate: int = 22050):
    t = np.arange(int(seconds * rate)) / rate
    return write_audio_file(path, (0.3 * np.sin(2 * np.pi * 220 * t))[:, None], rate, "flac", block=4096)


def test_encode_audio_longer_shorter_and_not_audio(tmp_path):
    from tests.support.cli import cli

    long_wav = write_wav(tmp_path / "long.wav", 1.0)
    r = cli("encode", "synth:tiny:6", "-o", str(tmp_path / "a.t360"), "--audio", str(long_wav), "--no-progress")
    assert "longer than the 0.20 s of frames: trimmed to 0.20 s" in r.stderr
    s = json.loads(cli("inspect", str(tmp_path / "a.t360"), "--json").stdout)
    assert s["frames"] == 6 and s["audio"]["packets"] >= 10 and s["audio"]["kbit_per_s"] <= 64
    assert s["header"]["extra"]["audio"]["codec"] == "opus"
    with RecordingReader(tmp_path / "a.t360") as rd:
        assert rd.index_report.rebuilds == 0 and rd.report.clean and len(rd) == 6
    short = write_flac(tmp_path / "short.flac", 0.05)  # FLAC at 22.05 kHz mono: resampled
    r = cli("encode", "synth:tiny:6", "-o", str(tmp_path / "b.t360"), "--audio", str(short), "--no-progress")
    assert "shorter than the 0.20 s of frames: padded with 0.15 s of silence" in r.stderr
    (tmp_path / "text.wav").write_text("not a sound at all\n" * 20)
    r = cli("encode", "synth:tiny:6", "-o", str(tmp_path / "c.t360"), "--audio", str(tmp_path / "text.wav"),
            "--no-progress", check=False)
    assert r.returncode == 1 and "text.wav: not an audio file" in r.stderr
    assert not (tmp_path / "c.t360").exists()  # refused before any encoding
    r = cli("encode", "synth:tiny:6", "-o", str(tmp_path / "d.t360"), "--audio", str(long_wav),
            "--audio-bitrate", "96000", "--no-progress", check=False)
    assert r.returncode == 2 and "64 kbit/s" in r.stderr


# ---- audio files in: load_audio, Ogg/Opus, import-ply --audio ---------------------------------
def first_click(pcm: np.ndarray, level: float = 0.6) -> float:
    """Seconds (at 48 kHz) of the first sample louder than ``level``: the click's onset (the
    tones these tests put under their clicks stay below it, a stereo one downmixed too)."""
    from viewer_py.synth.soundtrack import click_onsets

    onsets = click_onsets(pcm, threshold=level)
    assert len(onsets) == 1, onsets
    return onsets[0] / 48000


@pytest.mark.parametrize("rate", [500, 999, 768001])
def test_a_sample_rate_that_cannot_be_resampled_is_refused_naming_the_rate(tmp_path, rate):
    """A real WAV outside 1 kHz..768 kHz is refused before decoding, with one AudioError
    naming the file, its rate and the range taken (FFmpeg would resample 500 Hz: the limit
    is load_audio's own, so the message is the only place a user learns it)."""
    from viewer_py.codec.audio import AudioError, load_audio

    wav = write_wav(tmp_path / f"r{rate}.wav", 0.2, rate=rate, channels=1)
    with pytest.raises(AudioError) as e:
        load_audio(wav)
    assert str(e.value) == f"{wav}: sample rate {rate} Hz cannot be resampled to 48 kHz (1 kHz..768 kHz)"


def test_a_loud_stereo_file_is_mixed_to_mono_without_clipping(tmp_path):
    """A full-scale stereo file (both channels alike at 0.95) comes out at its own level, not
    above full scale: the mono mix is the channels' mean (FFmpeg's float downmix summed them
    at 0.707 each, 1.34 here, which clips wherever it is played)."""
    import wave

    from viewer_py.codec.audio import load_audio

    rate = 48000
    t = np.arange(rate // 2) / rate
    x = (0.95 * np.sin(2 * np.pi * 440 * t) * 32767).astype(np.int16)
    path = tmp_path / "loud.wav"
    with wave.open(str(path), "wb") as w:
        w.setnchannels(2)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(np.repeat(x[:, None], 2, 1).tobytes())
    pcm, meta = load_audio(path)
    assert meta["source_channels"] == 2 and pcm.shape[1] == 1
    peak = float(np.abs(pcm).max())
    assert 0.93 <= peak <= 0.96, peak


@pytest.mark.parametrize("rate, channels", [(1000, 1), (11025, 1), (44100, 2), (768000, 1)])
def test_an_odd_sample_rate_comes_out_at_48_khz_with_its_length_and_timing(tmp_path, rate, channels):
    """Both ends of the range and rates that do not divide 48 kHz: the PCM is 48 kHz mono, as
    long as the file (to 1 ms; 11025 Hz loses 2 samples to rounding) and its click is still
    at 0.3 s (the resampler adds no delay)."""
    from viewer_py.codec.audio import load_audio

    wav = write_wav(tmp_path / "odd.wav", 0.5, rate=rate, channels=channels, click_at=0.3)
    pcm, info = load_audio(wav)
    assert pcm.dtype == np.float32 and pcm.shape[1] == 1
    assert (info["source_rate"], info["source_channels"], info["codec"]) == (rate, channels, "pcm_s16le")
    assert info["seconds"] == len(pcm) / 48000 and abs(info["seconds"] - 0.5) <= 0.001, info
    assert abs(first_click(pcm) - 0.3) <= 0.0005


def write_ogg_opus(path, pcm: np.ndarray, bitrate: int = 64000):
    """``pcm`` (float32 mono at 48 kHz) as an Ogg/Opus file, with PyAV's libopus encoder."""
    return write_audio_file(path, pcm, 48000, "libopus", container="ogg", bitrate=bitrate)


def test_an_ogg_opus_file_loads_with_its_priming_skipped(tmp_path):
    """Ogg/Opus in: libopus starts 312 samples (6.5 ms) early and Ogg records that pre-skip
    in its OpusHead; FFmpeg's decoder drops them and the last page's granule position trims
    the padding. So the file decodes to exactly its input (measured: 1.000 s, the click at
    0.6000 s, the tone in phase); the 1 ms tolerance still catches an unskipped priming."""
    from viewer_py.codec.audio import load_audio

    sent = tone(1.0, hz=440.0, click_at=0.6)
    pcm, info = load_audio(write_ogg_opus(tmp_path / "in.opus", sent))
    assert (info["codec"], info["source_rate"], info["source_channels"]) == ("opus", 48000, 1)
    assert abs(info["seconds"] - 1.0) <= 0.001, info
    assert abs(first_click(pcm) - 0.6) <= 0.001
    half = slice(0, 24000)  # the tone before the click: 440 Hz, in phase with what was encoded
    spectrum = np.abs(np.fft.rfft(pcm[half, 0]))
    assert abs(np.argmax(spectrum) * 48000 / 24000 - 440) <= 2
    assert np.corrcoef(pcm[half, 0], sent[half, 0])[0, 1] > 0.95  # (6.5 ms late would be 0.6)


def test_import_ply_audio_fills_the_sequence_and_clicks_on_its_frame(tmp_path):
    """import-ply --audio on a folder of five PLY frames at 10 fps: a 0.8 s WAV (44.1 kHz
    stereo) is trimmed to the frames' 0.5 s, saying so; the recording keeps its index, every
    frame has its sound stored before it, and the click at 0.3 s of the file decodes at the
    capture time of frame 3."""
    from tests.support.cli import cli
    from viewer_py.format.gaussians import Gaussians
    from viewer_py.format.ply import write_ply
    from viewer_py.synth.performer import SyntheticPerformer

    frames = tmp_path / "frames"
    frames.mkdir()
    perf = SyntheticPerformer("tiny")
    for k in range(5):
        write_ply(frames / f"frame_{k}.ply", Gaussians.from_maps(perf.frame(k)))
    wav = write_wav(tmp_path / "take.wav", 0.8, click_at=0.3)
    rec = tmp_path / "seq.t360"
    r = cli("import-ply", str(frames), "-o", str(rec), "--fps", "10", "--gop", "5", "--views", "2", "--no-progress",
            "--audio", str(wav))
    assert "5 files as 5 frames" in r.stdout and f"{rec}: audio 0.50 s, Opus 26 packets" in r.stdout, r.stdout
    assert ("tele360 import-ply: the audio (take.wav) is 0.80 s, longer than the 0.50 s of frames: "
            "trimmed to 0.50 s") in r.stderr, r.stderr
    with RecordingReader(rec) as rd:
        assert len(rd) == 5 and rd.report.clean and rd.index_report.rebuilds == 0
        assert rd.header.extra["audio"] == {"codec": "opus", "sample_rate": 48000, "channels": 1, "bitrate": 32000}
        frame_ts = np.array([rd[i].timestamp for i in range(5)])
        before = [[parse_record(a)[0] for a in rd.audio_before(i)] for i in range(6)]
        sound = list(rd.iter_audio())
    assert np.allclose(frame_ts, np.arange(5) / 10)
    assert all(before[i] and all(a.timestamp < (i + 1) / 10 for a in before[i]) for i in range(5))
    assert [a.packet_index for a in sound] == list(range(26)) == [a.packet_index for b in before for a in b]
    # the sound covers the frames: from the first one's capture (the priming 6.5 ms before it)
    # to 1/fps after the last
    assert -0.01 < sound[0].timestamp - frame_ts[0] < 0 and sound[-1].timestamp + 0.02 >= frame_ts[-1] + 0.1
    tl = decode_to_timeline(sound, start=frame_ts[0])
    assert tl.seconds >= 0.5 and abs(first_click(tl.pcm) - frame_ts[3]) <= 0.002


def test_push_audio_is_recorded_and_played_back_in_step_with_the_frames(server, tmp_path):
    """push --audio --record: the server fans the sound out and records it between the
    frames; playing that recording back sends every frame's sound with it, re-stamped by as
    much as the frame (one clock)."""
    import sys

    from tests.support.servers import ROOT, TOKEN, kind, open_viewer, recv_until_quiet, write_tiny_recording
    from tests.support.waiting import wait_for

    srv = server()
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    wav = write_wav(tmp_path / "voice.wav", 20 / 30)
    r = subprocess.run([sys.executable, "-m", "tele360", "push", str(rec), f"{srv.ws}/ingest/pushed", "--token", TOKEN,
                        "--audio", str(wav), "--record"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0 and "0 refused" in r.stdout, r.stdout + r.stderr
    st = srv.get("/api/streams/pushed/stats")[1]
    assert st["frames_in"] == 20 and st["audio_in"] >= 30
    wait_for(lambda: srv.get("/api/recordings")[1] and not srv.app.state.server.recorders, what="the recording")
    name = srv.get("/api/recordings")[1][0]["name"]
    with RecordingReader(tmp_path / "recordings" / f"{name}.t360") as rd:
        stored = [parse_record(a)[0] for p in range(len(rd) + 1) for a in rd.audio_before(p)]
        frame_ts = [rd[i].timestamp for i in range(len(rd))]
        assert len(rd) == 20 and rd.report.clean and rd.header.extra["audio"]["codec"] == "opus"
    assert len(stored) >= 30 and stored[0].timestamp - frame_ts[0] < 0.01  # (the priming starts 6.5 ms early)
    assert srv.post(f"/api/recordings/{name}/open", {})[0] == 200
    v = open_viewer(f"{srv.ws}/ws/{name}")
    got = [parse_record(m)[0] for m in recv_until_quiet(v, quiet=1.0, limit=200)]
    v.close()
    sound = [g for g in got if isinstance(g, AudioRecord)]
    assert sound and kind(got[0].to_bytes()) == "H"
    # each packet comes just before the frame it was stored before, and keeps its distance to
    # that frame's timestamp (to SteadyShift's 40 ms)
    by_index = {a.packet_index: a for a in stored}
    pending, checked = [], 0
    for g in got[1:]:
        if isinstance(g, AudioRecord):
            pending.append(g)
            continue
        for a in pending:
            want = by_index[a.packet_index].timestamp - frame_ts[g.frame_index]
            assert abs((a.timestamp - g.timestamp) - want) <= 0.045, (a.packet_index, g.frame_index)
            checked += 1
        pending = []
    assert checked >= 20



# ---- the producer SDK: send_pcm ----------------------------------------------------------------
def test_send_pcm_is_recorded_where_it_was_captured(server, tmp_path):
    """Producer.send_pcm beside the frames (1/30 s of PCM before each, the first call stamped
    with frame 0's capture time): the server records every packet it encoded, and the
    recording decodes to the PCM sent, its click at the capture time it had (to 3 ms, well
    inside one 20 ms packet)."""
    from tests.support.servers import TOKEN, tiny_sequence
    from tests.support.waiting import wait_for
    from viewer_py.codec.audio import audio_header_extra
    from viewer_py.format.records import StreamHeader, retimestamp
    from viewer_py.transport.producer import Producer

    srv = server()
    h, raws = tiny_sequence(20, 10)
    h = StreamHeader.from_json({**h.to_json(), "extra": {**(h.extra or {}), "audio": audio_header_extra()}})
    t0, per_frame = 1000.0, 1600  # 30 fps: 1600 samples at 48 kHz per frame
    sent = tone(20 / 30, click_at=0.41)  # the click during frame 12

    async def push() -> tuple[Producer, int]:
        async with Producer(f"{srv.ws}/ingest/voice", TOKEN, record=True) as p:
            with pytest.raises(ValueError, match="capture timestamp of its first sample"):
                await p.send_pcm(sent[:per_frame])  # (no timestamp on the first call: refused, nothing sent)
            await p.send_header(h)
            packets = 0
            for i, raw in enumerate(raws):
                packets += await p.send_pcm(sent[i * per_frame:(i + 1) * per_frame, 0],
                                            timestamp=t0 if i == 0 else None)
                await p.send_record(retimestamp(raw, t0 + i / 30))
            packets += await p.flush_pcm()
            await asyncio.sleep(0.2)  # (refusals, if any, arrive)
        return p, packets

    p, packets = asyncio.run(push())
    assert p.errors == [] and p.audio_sent == packets == 35  # 20/30 s in 20 ms packets, and the encoder's delay
    wait_for(lambda: srv.get("/api/recordings")[1] and not srv.app.state.server.recorders, what="the recording")
    assert srv.get("/api/streams/voice/stats")[1]["audio_in"] == packets
    name = srv.get("/api/recordings")[1][0]["name"]
    with RecordingReader(tmp_path / "recordings" / f"{name}.t360") as rd:
        assert len(rd) == 20 and rd.report.clean and rd.header.extra["audio"]["codec"] == "opus"
        frame_ts = np.array([rd[i].timestamp for i in range(len(rd))])
        stored = list(rd.iter_audio())
    assert np.allclose(frame_ts, t0 + np.arange(20) / 30)
    assert [a.packet_index for a in stored] == list(range(packets))
    tl = decode_to_timeline(stored, start=t0)
    assert abs(tl.start + first_click(tl.pcm) - (t0 + 0.41)) <= 0.003
    n = min(len(tl.pcm), len(sent))
    assert np.corrcoef(tl.pcm[:n, 0], sent[:n, 0])[0, 1] > 0.95  # the tone too, in place (not shifted)


# ---- the demo's soundtrack --------------------------------------------------------------------
def test_demo_recording_clicks_at_the_footfall_frames(demo_rec):
    """The demo's sound is tied to its motion: decoded from the cached demo recording, every
    click starts within 1 ms of the capture time of the frame where a foot lands (frame
    18 k at 30 fps), i.e. on the frame-record clock, not just the audio's own."""
    from viewer_py.synth.soundtrack import FOOTFALL_PERIOD, click_onsets

    with RecordingReader(demo_rec) as r:
        assert r.header.extra["audio"]["codec"] == "opus" and r.report.clean and r.index_report.rebuilds == 0
        frame_ts = np.array([r[i].timestamp for i in range(len(r))])
        tl = decode_to_timeline(r.iter_audio(), start=frame_ts[0])
    landings = [round(k * FOOTFALL_PERIOD * 30) for k in range(3)]  # frames 0, 18, 36
    onsets = click_onsets(tl.pcm) / 48000 + tl.start
    assert len(onsets) == 3
    assert np.abs(onsets - frame_ts[landings]).max() < 0.001, (onsets, frame_ts[landings])
    assert abs(tl.seconds - 40 / 30) < 0.03


# ---- Python: render / export-mp4 carry the sound ----------------------------------------------
def ffprobe_streams(path) -> dict:
    out = subprocess.run(["ffprobe", "-v", "error", "-show_entries", "stream=codec_type,codec_name,start_time,duration",
                          "-of", "json", str(path)], capture_output=True, text=True, timeout=30, check=True).stdout
    return {s["codec_type"]: s for s in json.loads(out)["streams"]}


def mp4_sound_and_frame_times(path):
    """(decoded PCM of the MP4's audio from time 0, the video frames' presentation times)."""
    import av

    with av.open(str(path)) as c:
        vts = [float(f.pts * f.time_base) for f in c.decode(c.streams.video[0])]
    with av.open(str(path)) as c:
        chunks, first = [], None
        for f in c.decode(c.streams.audio[0]):
            first = float(f.pts * f.time_base) if first is None else first
            chunks.append(f.to_ndarray().reshape(-1))
    pcm = np.concatenate(chunks)
    assert abs(first) < 1e-6  # (the priming is skipped by the decoder: the sound starts at 0)
    return pcm, np.array(vts)


@pytest.fixture(scope="module")
def demo_rec(tmp_path_factory):
    from server.config import ServerConfig
    from server.sources.demo import ensure_demo_recording

    cfg = ServerConfig(data_dir=tmp_path_factory.mktemp("demo"), demo=True, demo_profile="tiny", demo_frames=40,
                       demo_codec="vp9", demo_rungs=[], progress=False)
    return ensure_demo_recording(cfg)[0]


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffprobe not installed")
def test_render_and_export_mp4_carry_the_sound_in_sync(demo_rec, tmp_path):
    from tests.support.cli import cli
    from viewer_py.synth.soundtrack import click_onsets

    out = tmp_path / "r.mp4"
    cli("render", str(demo_rec), "-o", str(out), "--size", "32x32", "--no-progress")
    st = ffprobe_streams(out)
    assert st["video"]["codec_name"] == "h264" and st["audio"]["codec_name"] == "opus"
    assert float(st["audio"]["start_time"]) == float(st["video"]["start_time"]) == 0.0
    assert abs(float(st["audio"]["duration"]) - float(st["video"]["duration"])) <= 0.021
    pcm, vts = mp4_sound_and_frame_times(out)
    onsets = click_onsets(pcm) / 48000
    landing_frames = [0, 18, 36]  # a foot lands every 0.6 s: frames 18 k at 30 fps
    assert len(onsets) == 3
    offsets = onsets - vts[landing_frames]  # > 0: the sound after its frame
    assert np.abs(offsets).max() < 0.005, offsets
    # export-mp4: the recorded Opus packets beside the MSB picture, both from 0, same length
    cli("export-mp4", str(demo_rec), "-o", str(tmp_path / "ex"))
    st = ffprobe_streams(tmp_path / "ex" / "msb.mp4")
    assert st["audio"]["codec_name"] == "opus" and float(st["audio"]["start_time"]) == 0.0
    assert abs(float(st["audio"]["duration"]) - float(st["video"]["duration"])) <= 0.021
    pcm, vts = mp4_sound_and_frame_times(tmp_path / "ex" / "msb.mp4")
    assert np.abs(click_onsets(pcm) / 48000 - vts[landing_frames]).max() < 0.005
    cli("import-mp4", str(tmp_path / "ex"), "-o", str(tmp_path / "back.t360"))
    with RecordingReader(demo_rec) as a, RecordingReader(tmp_path / "back.t360") as b:
        assert [(x.timestamp, x.packet) for x in a.iter_audio()] == [(x.timestamp, x.packet) for x in b.iter_audio()]
        assert b.index_report.rebuilds == 0 and len(b) == len(a)


def test_the_live_client_decodes_the_sound_in_step_with_the_frames(demo_rec, server, tmp_path):
    """A Python viewer of the demo recording played by the server: its decoded sound has a
    click within 45 ms of the capture (send) time of each footfall frame it received."""
    from viewer_py.synth.soundtrack import click_onsets
    from viewer_py.transport.live import open_live

    srv = server()
    (tmp_path / "recordings").mkdir(exist_ok=True)
    shutil.copy(demo_rec, tmp_path / "recordings" / "demo_clip.t360")
    assert srv.post("/api/recordings/demo_clip/open", {})[0] == 200
    with open_live(f"{srv.ws}/ws/demo_clip", timeout=30) as live:
        frames = []
        while len(frames) < 80:  # two passes of the 40-frame loop
            f = live.next_frame(30)
            frames.append((f.frame_index, f.record.timestamp))
        # the first footfall frame of a whole pass, then the sound of that pass
        start = next(k for k, (i, _) in enumerate(frames) if i == 0 and k > 0)
        t0 = frames[start][1]
        shown = {i: ts for i, ts in frames[start:start + 40]}
        tl = wait_for_sound(live, t0, 40 / 30)
    onsets = click_onsets(tl.pcm) / 48000 + tl.start
    want = np.array([shown[i] for i in (0, 18, 36) if i in shown])
    assert len(onsets) == len(want) >= 2
    assert np.abs(onsets - want).max() <= 0.045, onsets - want


def wait_for_sound(live, start: float, seconds: float, timeout: float = 10.0):
    from tests.support.waiting import wait_for

    return wait_for(lambda: (lambda tl: tl if tl is not None and tl.pcm.any() else None)(live.audio(start, seconds)),
                    timeout=timeout, what="the sound of the pass")
