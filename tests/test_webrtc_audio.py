"""The stream's sound as a WebRTC audio track (server/rtc_audio.py, docs/AUDIO.md "WebRTC
viewers"): the track alone (its clock, holes, overlaps, steps back, the join, its bounds and
its end), then a real server and a real aiortc client on 127.0.0.1: an offer with a recvonly
audio transceiver gets the demo's clicks as RTP (every 0.6 s) and no audio records on the
data channel; an offer without one gets the records. The browser's side is
tests/test_webrtc_audio_browser.py."""
from __future__ import annotations

import asyncio
import dataclasses
import time
from fractions import Fraction

import numpy as np
import pytest

from tests.support.offers import run_async
from tests.support.waiting import wait_for_async

pytestmark = [pytest.mark.timeout(120)]

RATE = 48000
FOOTFALL_S = 0.6  # viewer_py/synth/soundtrack.py FOOTFALL_PERIOD


def _records(seconds: float = 1.2, start: float = 100.0):
    """The demo's soundtrack (a click every 0.6 s, from 0) as audio records."""
    from viewer_py.codec.audio import encode_pcm
    from viewer_py.synth.soundtrack import soundtrack

    return encode_pcm(soundtrack(int(round(seconds * 30)), 30.0), start=start)


def _shift(rec, delta: float) -> bytes:
    return dataclasses.replace(rec, timestamp=rec.timestamp + delta).to_bytes()


async def _read(track, n: int, timeout: float = 20.0) -> list[tuple[int, bytes, float]]:
    """(pts, Opus packet, loop time returned) of ``n`` packets."""
    import av

    loop = asyncio.get_running_loop()
    out = []
    for _ in range(n):
        p = await asyncio.wait_for(track.recv(), timeout)
        assert isinstance(p, av.Packet) and p.time_base == Fraction(1, RATE)
        out.append((p.pts, bytes(p), loop.time()))
    return out


def _decode(packets) -> np.ndarray:
    """The packets decoded, each at its pts (the RTP timestamp aiortc gives it), from pts 0."""
    from viewer_py.codec.audio import OpusDecoder
    from viewer_py.format.records import AudioRecord

    dec = OpusDecoder(1)
    x = np.zeros(max(p for p, _, _ in packets) + 2 * 960, np.float32)
    for pts, data, _ in packets:
        _, pcm = dec.decode(AudioRecord(0, 0.0, 1, 960, data))
        lo = max(pts, 0)
        x[lo:pts + len(pcm)] = pcm[lo - pts:, 0]
    return x


# ---- the track alone ---------------------------------------------------------------------------
def test_track_keeps_every_sample_at_its_capture_time_and_paces_itself():
    """Fed at the capture pace with a hole, a 10 ms step back (an overlap) and a 0.4 s step
    back (a seek): the clicks come out at their capture times, to the millisecond, the hole
    stays a hole, RTP time never goes back, and packets come out at their time."""
    from server.rtc_audio import RecordsAudioTrack
    from viewer_py.synth.soundtrack import click_onsets

    recs = _records(1.2)  # 61 packets; clicks at 0 and 0.6 s
    plan = [(_shift(r, -0.010) if i >= 20 else r.to_bytes()) for i, r in enumerate(recs) if not 10 <= i < 15]
    plan.append(_shift(recs[3], recs[-1].timestamp - recs[3].timestamp - 0.01 + 0.02 - 0.4))  # a seek back

    async def go():
        # a jitter buffer of 0.15 s: a busy machine wakes the feeder late by tens of ms, and sound
        # too late for its slot is cut (that case has its own test below); this one is about time
        track = RecordsAudioTrack(1, 32000, start_delay_s=0.15)

        async def feed():  # at the capture pace, on an absolute schedule (no drift)
            loop = asyncio.get_running_loop()
            start = loop.time()
            for i, data in enumerate(plan):
                track.push(data)
                await asyncio.sleep(max(0.0, start + 0.02 * (i + 1) - loop.time()))

        feeder = asyncio.ensure_future(feed())
        got = await _read(track, len(plan) + 2)  # (+2: a packet of silence on each side of the hole)
        await feeder
        return track, got

    track, got = run_async(go())
    st = track.stats()
    assert st["holes"] == 1 and st["overlaps"] == 1 and st["rebased"] == 1 and st["cut_samples"] == 0, st
    pts = [p for p, _, _ in got]
    steps = [b - a for a, b in zip(pts, pts[1:])]
    assert sorted(set(steps)) == [960, 4 * 960] and steps.count(4 * 960) == 1, steps  # one jump: the hole
    x = _decode(got)
    pre = round((recs[0].timestamp - 100.0) * -RATE)  # (pts 0 is the first packet's first decoded sample)
    want = np.array([pre, pre + round(0.590 * RATE)])  # the second click 10 ms early, as stamped
    onsets = click_onsets(x[:, None], threshold=0.3)[:2]
    assert np.all(np.abs(onsets - want) <= 0.002 * RATE), (onsets, want)
    hole = slice(int((0.2 + 0.03) * RATE) + pre, int(0.3 * RATE) + pre - 960)
    assert np.abs(x[hole]).max() == 0.0  # nothing in the hole (RTP time jumps over it)
    # paced on the capture clock: packets come out at their time, the hole's time included
    span = (got[-1][2] - got[0][2]) * 1000
    want_ms = (pts[-1] - pts[0]) / RATE * 1000
    assert want_ms * 0.8 - 60 <= span <= want_ms + 400, (span, want_ms)
    assert 6000 <= st["bytes_out"] * 8 / (len(got) * 0.02) <= 48000  # the stream's bit rate, not aiortc's 96 kbit/s


def test_track_joins_at_the_newest_sound_is_bounded_and_ends_when_stopped():
    from aiortc.mediastreams import MediaStreamError

    from server.rtc_audio import MAX_SLOTS, START_KEEP_S, RecordsAudioTrack

    recs = _records(6.0)
    assert len(recs) > MAX_SLOTS + 20

    async def go():
        track = RecordsAudioTrack(1)
        for r in recs[:50]:  # a late joiner's second of sound, at once
            track.push(r.to_bytes())
        first = (await _read(track, 1))[0]
        newest = round((recs[49].timestamp - recs[0].timestamp) * RATE)
        assert newest - START_KEEP_S * RATE - 2 * 960 <= first[0] <= newest, (first[0], newest)  # not a second behind
        assert track.stats()["dropped"] >= 40
        for r in recs[50:]:  # a sender that stopped reading: what waits stays bounded
            track.push(r.to_bytes())
        assert track.stats()["queued"] == MAX_SLOTS
        track.stop()
        track = RecordsAudioTrack(1)
        waiting = asyncio.ensure_future(track.recv())  # waits for sound that does not come...
        await asyncio.sleep(0.05)
        assert not waiting.done()
        track.stop()  # ... until the peer leaves
        with pytest.raises(MediaStreamError):
            await asyncio.wait_for(waiting, 5)
        track.push(recs[0].to_bytes())  # (after the end: ignored)
        assert track.stats()["queued"] == 0

    run_async(go())


def test_sound_that_comes_too_late_for_its_slot_makes_the_rest_wait_longer():
    from server.rtc_audio import START_DELAY_S, RecordsAudioTrack

    recs = _records(0.2)

    async def go():
        track = RecordsAudioTrack(1)
        track.push(recs[0].to_bytes())  # slot 0
        track.push(_shift(recs[1], 0.010))  # 10 ms later than back to back: the rest of slot 1 and half of slot 2
        got = await _read(track, 2)
        assert [p for p, _, _ in got] == [-312, 960 - 312]  # (libopus's look-ahead: the first packet starts 312 samples early)
        await _read(track, 1)  # slot 2 goes, half of it still to come...
        track.push(_shift(recs[2], 0.010))  # ... too late: cut, and the track waits 20 ms longer from now on
        return track.stats()

    st = run_async(go())
    assert st["cut_samples"] == 480 and st["delay_ms"] == round((START_DELAY_S + 0.02) * 1000, 1), st


def test_offer_check_takes_an_audio_section_and_refuses_a_video_one():
    from aiortc import RTCPeerConnection

    from server.rtc_audio import offer_has_audio
    from server.webrtc import check_offer_sdp
    from viewer_py.transport.ice_policy import gathering_on, rtc_configuration

    async def offer(*kinds):
        pc = RTCPeerConnection(rtc_configuration())
        pc.createDataChannel("tele360")
        for k in kinds:
            pc.addTransceiver(k, direction="recvonly")
        with gathering_on(["127.0.0.1"]):
            await pc.setLocalDescription(await pc.createOffer())
        sdp = pc.localDescription.sdp
        await pc.close()
        return sdp

    plain, audio, video = (run_async(offer(*k)) for k in ((), ("audio",), ("audio", "video")))
    check_offer_sdp(plain)
    check_offer_sdp(audio)
    assert not offer_has_audio(plain) and offer_has_audio(audio)
    with pytest.raises(ValueError, match="at most one m=audio"):
        check_offer_sdp(video)


# ---- a real server and a real aiortc client ---------------------------------------------------
@pytest.fixture(scope="module")
def demo_server(tmp_path_factory):
    from server.config import ServerConfig
    from tests.support.servers import ServerThread

    # one rung, VP9, 36 frames: a foot lands at frames 0 and 18 of each 1.2 s loop
    srv = ServerThread(ServerConfig(progress=False, demo=True, demo_profile="tiny", demo_frames=36, demo_gop=6,
                                    demo_codec="vp9", demo_rungs=[],
                                    data_dir=tmp_path_factory.mktemp("rtcaudio"))).start()
    yield srv
    srv.stop()


async def _watch(srv, with_track: bool, seconds: float):
    """Watch the demo over WebRTC for ``seconds`` of sound (of records, or of the track):
    ({record kind: count} on the data channel, the track's frames [(pts, mono int16)], the
    hub viewer's stats)."""
    from viewer_py.format.chunks import ChunkAssembler
    from viewer_py.format.records import peek
    from viewer_py.transport.webrtc_client import connect

    kinds: dict[int, int] = {}
    asm = ChunkAssembler()
    frames: list[tuple[int, np.ndarray]] = []
    readers = []

    def on_message(m):
        r = asm.push(m)
        if r is not None:
            k = peek(r).kind
            kinds[k] = kinds.get(k, 0) + 1

    async def read(track):
        while True:
            f = await track.recv()
            frames.append((f.pts, f.to_ndarray().reshape(-1, len(f.layout.channels))[:, 0].copy()))

    def on_track(track):
        readers.append(asyncio.ensure_future(read(track)))

    pc, _ = await connect(srv.http, "demo", on_message=on_message, on_track=on_track if with_track else None,
                          timeout=30)
    try:
        n = int(seconds / 0.02)
        if with_track:
            await wait_for_async(lambda: len(frames) >= n, timeout=60, what=f"{n} frames of the audio track")
        else:
            await wait_for_async(lambda: kinds.get(0x41, 0) >= n, timeout=60, what=f"{n} audio records")
        stream = srv.app.state.server.hub.get("demo")
        viewers = [v.stats() for v in stream.viewers if v.transport == "webrtc"]
    finally:
        await pc.close()
        for t in readers:
            t.cancel()
    return kinds, frames, viewers


def _clicks(frames) -> np.ndarray:
    """Click onsets (seconds on the track's RTP clock) in the received frames."""
    from viewer_py.synth.soundtrack import click_onsets

    p0 = frames[0][0]
    x = np.zeros(frames[-1][0] - p0 + len(frames[-1][1]), np.float32)
    for p, a in frames:
        x[p - p0:p - p0 + len(a)] = a / 32768.0
    # (twice through Opus, the clicks' peaks are 0.35-0.6 over a tone of 0.09)
    return click_onsets(x[:, None], threshold=0.25) / RATE, float(np.sqrt(np.mean(x ** 2)))


def test_webrtc_viewer_with_an_audio_transceiver_gets_the_clicks_as_an_rtp_track(demo_server):
    kinds, frames, viewers = run_async(_watch(demo_server, True, 3.2), timeout=90)
    assert kinds.get(0x46, 0) > 10, kinds  # the picture on the data channel...
    assert kinds.get(0x41, 0) == 0, kinds  # ... and no audio records beside the track: one sound
    onsets, rms = _clicks(frames)
    assert rms > 0.03, rms  # not silence (the tone alone is ~0.06 rms)
    gaps = np.diff(onsets)
    # a footfall every 0.6 s on the RTP clock (a click lost to a busy machine's cut leaves 1.2 s)
    steps = gaps / FOOTFALL_S
    assert len(gaps) >= 3 and abs(np.median(gaps) - FOOTFALL_S) < 0.005, gaps
    assert np.all(np.abs(steps - np.round(steps)) * FOOTFALL_S < 0.015) and np.all(np.round(steps) >= 1), gaps
    assert [v["audio_path"] for v in viewers] == ["webrtc-track"], viewers
    assert viewers[0]["audio_sent"] > 100


def test_webrtc_viewer_without_one_gets_the_audio_records(demo_server):
    kinds, frames, viewers = run_async(_watch(demo_server, False, 2.2), timeout=90)  # (1 s of it: the join's)
    assert kinds.get(0x41, 0) >= 110 and kinds.get(0x46, 0) > 5 and not frames, kinds
    assert [v["audio_path"] for v in viewers] == ["records"], viewers


def test_the_track_ends_with_its_peer(demo_server):
    """A peer that leaves takes its track and its hub viewer with it."""
    mgr = demo_server.app.state.server.webrtc

    async def go():
        await _watch(demo_server, True, 0.2)
        await wait_for_async(lambda: not mgr.sessions, timeout=20, what="the session closed")

    t0 = time.monotonic()
    run_async(go(), timeout=60)
    stream = demo_server.app.state.server.hub.get("demo")
    assert not [v for v in stream.viewers if v.transport == "webrtc"]
    assert time.monotonic() - t0 < 40
