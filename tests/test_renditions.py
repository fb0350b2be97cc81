"""Renditions (docs/FORMAT.md 6.1, docs/SERVER.md "Renditions"): the same frames in HEVC and
VP9 -- encoded together, stored side by side, served, pushed by producers, viewed from Python."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from server.config import ServerConfig
from server.sources import demo_cache_key
from viewer_py.decode.frames import iter_recording
from viewer_py.format.recording import RecordingReader
from viewer_py.format.records import AudioRecord, FrameRecord, StreamHeader
from viewer_py.format.renditions import check_aligned, header_renditions, rendition_files, rendition_path

from tests.support.servers import ROOT, ServerThread, TOKEN, close_of, open_producer, open_viewer, parse, recv_n
from tests.support.waiting import wait_for

pytestmark = pytest.mark.timeout(180)
FRAMES = 12


def tele360(*args, cwd):
    r = subprocess.run([sys.executable, "-m", "tele360", *args], cwd=cwd, capture_output=True, text=True,
                       timeout=170, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stdout + r.stderr
    return r


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    """hevc+vp9 renditions of the tiny performer, lossless (qp 0) and lossy (qp 28)."""
    d = tmp_path_factory.mktemp("renditions")
    for qp in (0, 28):
        tele360("encode", f"synth:tiny:{FRAMES}", "-o", f"q{qp}.t360", "--codec", "hevc,vp9", "--qp", str(qp),
                "--gop", "5", "--no-progress", cwd=d)
    return d


def test_encode_writes_aligned_renditions(recs):
    files = rendition_files(recs / "q28.t360")
    assert list(files) == ["hevc", "vp9"] and files["vp9"] == rendition_path(recs / "q28.t360", "vp9")
    readers = {c: RecordingReader(p) for c, p in files.items()}
    try:
        check_aligned(readers)
        for c, r in readers.items():
            assert r.header.codec == c and header_renditions(r.header) == ["hevc", "vp9"] and len(r) == FRAMES
        for i in range(FRAMES):  # same frames, keyframes, ranges, cameras, timestamps; other access units
            a, b = (parse(readers[c].raw_at(i)) for c in ("hevc", "vp9"))
            assert (a.frame_index, a.keyframe, a.timestamp) == (b.frame_index, b.keyframe, b.timestamp)
            assert a.ranges == b.ranges and np.array_equal(a.cameras, b.cameras) and a.msb != b.msb
        # a reader unaware of renditions sees two plain recordings
        info = json.loads(tele360("inspect", "q28.vp9.t360", "--json", cwd=recs).stdout)
        assert info["header"]["codec"] == "vp9" and info["frames"] == FRAMES
    finally:
        for r in readers.values():
            r.close()


def test_renditions_decode_identically(recs):
    for qp in (0, 28):
        hevc = list(iter_recording(recs / f"q{qp}.t360"))
        vp9 = list(iter_recording(recs / f"q{qp}.vp9.t360"))
        assert len(hevc) == len(vp9) == FRAMES
        for a, b in zip(hevc, vp9):
            # the MSB stream is lossless in every codec: the same Gaussians in the same order
            assert np.array_equal(a.view, b.view) and np.array_equal(a.pixel, b.pixel)
            assert np.array_equal(a.codes.position >> 8, b.codes.position >> 8)
            if qp == 0:  # lossless LSB too: every code identical
                assert a.codes.equals(b.codes)


def test_missing_or_misaligned_rendition_is_refused(recs, tmp_path):
    import shutil

    from viewer_py.format.recording import RecordingError

    shutil.copy(recs / "q28.t360", tmp_path / "a.t360")
    with pytest.raises(RecordingError, match="rendition vp9 is missing"):
        rendition_files(tmp_path / "a.t360")
    shutil.copy(recs / "q0.vp9.t360", tmp_path / "a.vp9.t360")  # same frames, another QP: still aligned
    shutil.copy(recs / "q0.t360", tmp_path / "b.t360")
    with RecordingReader(tmp_path / "a.t360") as a, RecordingReader(tmp_path / "b.t360") as b:
        check_aligned({"hevc": a, "vp9": b})
    with pytest.raises(RecordingError, match="primary"):
        rendition_files(recs / "q28.vp9.t360")


def _viewer_records(srv, path: str, n: int):
    v = open_viewer(f"{srv.ws}{path}")
    try:
        return [parse(m) for m in recv_n(v, n, timeout=60)]
    finally:
        v.close()


def test_server_serves_every_rendition(recs, tmp_path):
    import shutil

    for f in ("q28.t360", "q28.vp9.t360"):
        shutil.copy(recs / f, tmp_path / f.replace("q28", "clip"))
    srv = ServerThread(ServerConfig(demo=False, progress=False, data_dir=tmp_path / "data", control_token=TOKEN,
                                    recordings=[tmp_path / "clip.t360"])).start()
    try:
        wait_for(lambda: srv.app.state.server.hub.get("clip") is not None, timeout=60)
        desc = srv.get("/api/streams/clip")[1]
        assert [r["codec"] for r in desc["renditions"]] == ["hevc", "vp9"]
        assert desc["renditions"][1]["ws_url"] == "/ws/clip?codec=vp9"
        assert desc["renditions"][1]["codec_strings"]["lsb"].startswith("vp09.01")
        for codec in ("hevc", "vp9"):
            got = _viewer_records(srv, f"/ws/clip?codec={codec}", 4)
            assert isinstance(got[0], StreamHeader) and got[0].codec == codec
            assert all(isinstance(r, FrameRecord) for r in got[1:]) and got[1].keyframe
        assert _viewer_records(srv, "/ws/clip", 1)[0].codec == "hevc"  # no ?codec=: the primary
        v = open_viewer(f"{srv.ws}/ws/clip?codec=av1")
        code, reason = close_of(v)
        assert code == 4406 and "hevc, vp9" in reason
        # playback controls act on every rendition together (shared playback: the control token);
        # paused first, so the player does not move on between the seek and the checks
        auth = {"Authorization": f"Bearer {TOKEN}"}
        srv.post("/api/streams/clip/control", {"action": "pause"}, headers=auth)
        st = srv.post("/api/streams/clip/control", {"action": "seek", "frame": 7}, headers=auth)[1]
        assert st["frame_index"] == 7
        alt = srv.app.state.server.hub.get("clip").alternates["vp9"]
        assert alt.last_frame_index == 7
        # Python viewer and snapshot: any rendition; at qp 28 the pictures differ only by LSB coding.
        # The cursor is paused, so both snapshots are of the same frame (a joiner of a paused stream
        # gets the GOP up to the shown frame: its first decoded frame is that GOP's keyframe)
        from viewer_py.transport.live import snapshot_frame

        a = snapshot_frame(f"{srv.ws}/ws/clip?codec=hevc")
        b = snapshot_frame(f"{srv.ws}/ws/clip?codec=vp9")
        assert a.frame_index == b.frame_index == 5, (a.frame_index, b.frame_index)  # the keyframe before 7 (GOP 5)
        assert a.header.codec == "hevc" and b.header.codec == "vp9" and len(a) == len(b) > 0
        # a per-viewer playback cursor (?session=) plays any rendition too, with its own controls
        sid = "renditions-session-0001"
        v = open_viewer(f"{srv.ws}/ws/clip?session={sid}&codec=vp9")
        try:
            got = [parse(m) for m in recv_n(v, 3, timeout=60)]
            assert isinstance(got[0], StreamHeader) and got[0].codec == "vp9"
            assert all(isinstance(r, FrameRecord) for r in got[1:])
            srv.post(f"/api/streams/clip/sessions/{sid}/control", {"action": "pause"})  # (so it stays at 3)
            st = srv.post(f"/api/streams/clip/sessions/{sid}/control", {"action": "seek", "frame": 3})[1]
            assert st["frame_index"] == 3
            (ps,) = srv.app.state.server.hub.get("clip").controls.sessions.sessions.values()
            # a cursor reads only the renditions watched (here VP9: the primary has no viewer)
            assert ps.stream.alternates["vp9"].last_frame_index == 3 and ps.stream.last_frame_index is None
            assert ps.stream.alternates["vp9"] is not alt and len(ps.stream.alternates["vp9"].viewers) == 1
            assert ps.player.readers is srv.app.state.server.hub.get("clip").controls.readers  # shared, not reopened
            assert srv.get("/api/streams/clip")[1]["viewers"] == 1  # counted across renditions and sessions
        finally:
            v.close()
    finally:
        srv.stop()


def test_producer_pushes_two_renditions(recs, tmp_path):
    srv = ServerThread(ServerConfig(demo=False, progress=False, data_dir=tmp_path, ingest_token=TOKEN)).start()
    producers = {}
    try:
        readers = {c: RecordingReader(p) for c, p in rendition_files(recs / "q28.t360").items()}
        for c in ("vp9", "hevc"):  # either may come first: the first creates the stream
            producers[c] = open_producer(f"{srv.ws}/ingest/live?codec={c}")
            producers[c].send(readers[c].header_bytes())
        wait_for(lambda: srv.app.state.server.hub.get("live") is not None
                 and len(srv.app.state.server.hub.get("live").renditions) == 2, timeout=60)
        desc = srv.get("/api/streams/live")[1]
        assert sorted(r["codec"] for r in desc["renditions"]) == ["hevc", "vp9"]
        viewers = {c: open_viewer(f"{srv.ws}/ws/live?codec={c}") for c in ("hevc", "vp9")}
        for i in range(6):
            for c in ("hevc", "vp9"):
                producers[c].send(readers[c].raw_at(i))
        for c, v in viewers.items():
            got = [parse(m) for m in recv_n(v, 7, timeout=60)]
            assert got[0].codec == c and [r.frame_index for r in got[1:]] == list(range(6))
            v.close()
        # the primary (vp9: it came first) already has its producer, with or without ?codec=
        for url in ("/ingest/live", "/ingest/live?codec=vp9"):
            assert close_of(open_producer(f"{srv.ws}{url}"))[0] == 4409
        # a header in another codec than the connection's ?codec= is refused
        p = open_producer(f"{srv.ws}/ingest/other?codec=vp9")
        p.send(readers["hevc"].header_bytes())
        assert "rendition" in json.loads(p.recv(timeout=30))["error"]
        p.close()
        for r in readers.values():
            r.close()
    finally:
        for p in producers.values():
            p.close()
        srv.stop()


def test_demo_has_hevc_and_vp9_renditions(tmp_path):
    cfg = ServerConfig(demo=True, demo_profile="tiny", demo_frames=6, demo_gop=3, progress=False, data_dir=tmp_path)
    assert cfg.demo_codecs == ["hevc", "vp9"]
    srv = ServerThread(cfg).start()
    try:
        _viewer_records(srv, "/ws/demo?codec=vp9", 1)  # waits while the demo encodes
        # the first start serves the best rung, then the ladder (its viewers reconnect once)
        wait_for(lambda: srv.app.state.server.sources["demo"].info.get("ladder") == "ready", timeout=60)
        v = open_viewer(f"{srv.ws}/ws/demo?codec=vp9&rung=0")  # (pinned: no rung switch headers)
        try:
            header = parse(v.recv(timeout=60))
            first = parse(v.recv(timeout=60))
            while isinstance(first, AudioRecord):  # (a joiner gets the last second of the demo's sound first)
                first = parse(v.recv(timeout=60))
        finally:
            v.close()
        assert header.codec == "vp9" and first.keyframe
        desc = srv.get("/api/streams/demo")[1]
        assert [r["codec"] for r in desc["renditions"]] == ["hevc", "vp9"]
        assert desc["startup"]["renditions"] == ["hevc", "vp9"]
    finally:
        srv.stop()
    name, _ = demo_cache_key(cfg)
    assert "hevc+vp9" in name
    assert (tmp_path / "demo" / f"{name}.t360").is_file() and (tmp_path / "demo" / f"{name}.vp9.t360").is_file()
    assert not list((tmp_path / "demo").glob(".*tmp*"))


def test_push_sends_every_rendition(recs, tmp_path):
    srv = ServerThread(ServerConfig(demo=False, progress=False, data_dir=tmp_path, ingest_token=TOKEN)).start()
    try:
        r = subprocess.run([sys.executable, "-m", "tele360", "push", str(recs / "q28.t360"),
                            f"{srv.ws}/ingest/pushed", "--token", TOKEN, "--fast"], capture_output=True, text=True,
                           timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert r.returncode == 0, r.stdout + r.stderr
        assert r.stdout.count(f"sent {FRAMES} frames") == 2 and "codec=vp9" in r.stdout
        stream = srv.app.state.server.hub.get("pushed")
        assert sorted(x.header.codec for x in stream.renditions) == ["hevc", "vp9"]
        assert all(x.frames_in == FRAMES for x in stream.renditions)
    finally:
        srv.stop()


def test_damaged_record_in_one_rendition_is_skipped_there_only(recs, tmp_path):
    """Every rendition's records are verified before re-stamping: a damaged VP9 record is
    skipped (and listed, with its codec) in the VP9 rendition; the HEVC primary plays on."""
    import shutil

    from server.sources import RecordingPlayer
    from tests.support.records import damage

    for f in ("q28.t360", "q28.vp9.t360"):
        shutil.copy(recs / f, tmp_path / f)
    path = tmp_path / "q28.t360"
    bad = damage(rendition_path(path, "vp9"), 2, "payload")
    player = RecordingPlayer("clip", path, loop=False)
    try:
        hevc, vp9 = player.stream, player.stream.alternates["vp9"]
        got = {"hevc": [], "vp9": []}
        hevc.listeners.append(lambda item: item.kind == "frame" and got["hevc"].append(item.frame_index))
        vp9.listeners.append(lambda item: item.kind == "frame" and got["vp9"].append(item.frame_index))
        for entry in player._load(range(len(player.reader))):
            player._publish(entry)
        n = len(player.reader)
        assert got["hevc"] == list(range(n))  # the primary is untouched
        assert bad not in got["vp9"] and len(got["vp9"]) == n - 1
        st = player.state()
        assert st["damaged_records"] == 1 and st["damaged"][0]["codec"] == "vp9"
        assert st["damaged"][0]["position"] == 2 and "Record" in st["damaged"][0]["error"]
        assert st["frame_index"] == got["hevc"][-1]
    finally:
        player._close(player.readers)


def test_webrtc_viewer_gets_any_rendition(recs, tmp_path):
    """POST /offer?codec=vp9: an aiortc data channel on 127.0.0.1 (the client and the server
    gather on loopback only, server/routers/webrtc.py) carries the VP9 rendition's header and
    records, the same as the WebSocket's ?codec=vp9; an unknown codec is refused with 406."""
    pytest.importorskip("aiortc")
    import asyncio
    import shutil

    from viewer_py.format.records import parse_record
    from viewer_py.transport.live import LiveError, open_live, snapshot_frame
    from viewer_py.transport.webrtc_client import SignalingError, iter_webrtc_records, webrtc_records

    for f in ("q28.t360", "q28.vp9.t360"):
        shutil.copy(recs / f, tmp_path / f.replace("q28", "clip"))
    files = {c: RecordingReader(tmp_path / n) for c, n in (("hevc", "clip.t360"), ("vp9", "clip.vp9.t360"))}
    frames = {c: {r.frame_index: r for r in (parse_record(r.raw_at(i))[0] for i in range(len(r)))}
              for c, r in files.items()}
    srv = ServerThread(ServerConfig(demo=False, progress=False, data_dir=tmp_path / "data", control_token=TOKEN,
                                    recordings=[tmp_path / "clip.t360"])).start()
    try:
        wait_for(lambda: srv.app.state.server.hub.get("clip") is not None, timeout=60)
        v = open_viewer(f"{srv.ws}/ws/clip?codec=vp9")
        try:
            ws_header = recv_n(v, 1, timeout=60)[0]
        finally:
            v.close()
        for codec in ("vp9", "hevc", None):
            it = iter_webrtc_records(srv.http, "clip", codec=codec, max_records=4, timeout=30)
            try:
                raw = list(it)
            finally:
                it.close()
            got = [parse_record(d)[0] for d in raw]
            want = codec or "hevc"  # no codec: the primary
            assert len(got) == 4 and isinstance(got[0], StreamHeader) and got[0].codec == want
            if want == "vp9":
                assert raw[0] == ws_header  # the header the WebSocket sends for ?codec=vp9
            assert all(isinstance(r, FrameRecord) for r in got[1:]) and got[1].keyframe
            for r in got[1:]:  # the rendition file's own pictures, not the primary's
                ref = frames[want][r.frame_index]
                assert (r.msb, r.lsb) == (ref.msb, ref.lsb)
            other = frames["hevc" if want == "vp9" else "vp9"][got[1].frame_index]
            assert got[1].msb != other.msb
        # an unknown codec: refused at signaling, with the codecs the stream has
        async def offer_av1():
            async for _ in webrtc_records(srv.http, "clip", codec="av1", timeout=20):
                pass
        with pytest.raises(SignalingError, match=r"HTTP 406: stream clip has no av1 rendition \(it has hevc, vp9\)") as e:
            asyncio.run(offer_av1())
        assert e.value.status == 406
        assert not srv.app.state.server.webrtc.sessions  # nothing was reserved for it
        # tele360 snapshot webrtc+http://HOST:PORT/NAME?codec=vp9
        a = snapshot_frame(f"webrtc+{srv.http}/clip?codec=vp9")
        local = {f.record.frame_index: f for f in iter_recording(tmp_path / "clip.vp9.t360")}
        assert a.header.codec == "vp9" and len(a) > 0
        assert a.codes.equals(local[a.record.frame_index].codes)  # decoded here, as from the file
        with pytest.raises(LiveError, match="no av1 rendition"):
            with open_live(f"webrtc+{srv.http}/clip?codec=av1", retries=3) as live:
                live.next_frame(30)
    finally:
        srv.stop()
