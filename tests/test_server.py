"""Server tests: real uvicorn on loopback, real websockets clients, tiny records."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from server.config import ConfigError, ServerConfig, origin_allowed
from server.sources import demo_cache_key, ensure_demo_recording, recording_path
from viewer_py.format.recording import RecordingReader
from viewer_py.format.records import AudioRecord, DecodedRecord, FrameRecord, StreamHeader, envelope, KIND_HEADER

from tests.support.servers import (
    Collector, ROOT, ServerProcess, ServerThread, TOKEN, close_of, fake_frame, fake_header, frame_index, http_json,
    is_key, kind, make_config, open_producer, open_viewer, parse, recv_n, recv_through, recv_until_quiet,
    tiny_sequence, write_tiny_recording,
)
from tests.support.waiting import wait_for

pytestmark = pytest.mark.timeout(60)
AUTH = {"Authorization": f"Bearer {TOKEN}"}  # shared playback control: the ingest token doubles as control token


def start_stream(srv, name="live", header=None):
    """A connected producer that has sent the header; waits until the stream exists."""
    header = header or tiny_sequence()[0]
    p = open_producer(f"{srv.ws}/ingest/{name}")
    p.send(header.to_bytes())
    wait_for(lambda: srv.app.state.server.hub.get(name) is not None, what="stream creation")
    return p


def errors_of(p, n: int, timeout: float = 5.0) -> list[dict]:
    out = []
    while len(out) < n:
        m = p.recv(timeout=timeout)
        assert isinstance(m, str), "expected a JSON error message"
        out.append(json.loads(m))
    return out


# ---- fan-out -----------------------------------------------------------------------------
def test_producer_and_two_viewers_get_identical_records(server):
    srv = server()
    header, recs = tiny_sequence()
    p = start_stream(srv)
    v1, v2 = open_viewer(f"{srv.ws}/ws/live"), open_viewer(f"{srv.ws}/ws/live")
    wait_for(lambda: len(srv.app.state.server.hub.get("live").viewers) == 2, what="two viewers")
    for r in recs:
        p.send(r)
    got1, got2 = recv_n(v1, 1 + len(recs)), recv_n(v2, 1 + len(recs))
    assert got1 == got2
    assert got1[0] == header.to_bytes()
    assert got1[1:] == list(recs)  # byte-identical records, in order, none lost
    for ws in (p, v1, v2):
        ws.close()


def test_late_joiner_starts_at_latest_keyframe(server):
    srv = server()
    header, recs = tiny_sequence()  # GOP 10: keyframes at 0, 10, 20, 30
    p = start_stream(srv)
    for r in recs[:15]:
        p.send(r)
    wait_for(lambda: srv.app.state.server.hub.get("live").last_frame_index == 14, what="15 frames in")
    v = open_viewer(f"{srv.ws}/ws/live")
    got = recv_n(v, 1 + 5)
    assert kind(got[0]) == "H"
    assert is_key(got[1]) and frame_index(got[1]) == 10  # first frame record is the GOP's keyframe
    assert [frame_index(m) for m in got[1:]] == [10, 11, 12, 13, 14]
    p.send(recs[15])
    assert frame_index(v.recv(timeout=30)) == 15
    p.close()
    v.close()


def test_throttled_viewer_drops_only_its_own_frames(server):
    srv = server(queue_frames=30)
    header = fake_header(gop=10)
    p = start_stream(srv, header=header)
    healthy = Collector(open_viewer(f"{srv.ws}/ws/live"))
    slow = Collector(open_viewer(f"{srv.ws}/ws/live", rcvbuf=8192), delay=0.5)  # reads 2 records a second
    healthy.start()
    slow.start()
    wait_for(lambda: len(srv.app.state.server.hub.get("live").viewers) == 2, what="two viewers")
    sent = []
    t0 = time.monotonic()
    for i in range(160):  # 160 x 256 KB at 80 fps (40 MB): far more than the slow viewer's buffers
        rec = fake_frame(i, gop=10, au_bytes=128 * 1024)
        p.send(rec)
        sent.append(rec)
        time.sleep(max(0.0, t0 + (i + 1) / 80 - time.monotonic()))
    producer_secs = time.monotonic() - t0
    try:
        wait_for(lambda: len(healthy.frames()) == len(sent), timeout=30, what="healthy viewer to get everything")
    finally:
        stats = srv.get("/api/streams/live/stats")[1]
        print("received", len(healthy.frames()), "of", len(sent), stats["viewers"])
    assert healthy.frames() == sent  # every frame, in order, byte-identical
    assert producer_secs < 30.0  # never held back by the slow viewer (it alone would take 80 s; paced: 2 s)
    by_id = {v["id"]: v for v in stats["viewers"]}
    assert len(by_id) == 2
    dropped = sorted(v["dropped"] for v in by_id.values())
    assert dropped[0] == 0 and dropped[1] > 0, stats["viewers"]
    slow.stop()
    # What the slow viewer got is decodable: after every gap comes a keyframe.
    idx = [frame_index(m) for m in slow.frames()]
    keys = [is_key(m) for m in slow.frames()]
    assert idx == sorted(idx)
    for k in range(1, len(idx)):
        if idx[k] != idx[k - 1] + 1:
            assert keys[k], f"frame {idx[k]} follows {idx[k - 1]} but is not a keyframe"
    healthy.stop()
    p.close()


# ---- producers --------------------------------------------------------------------------
def test_producer_disconnect_and_reconnect_mid_gop(server):
    srv = server()
    header, recs = tiny_sequence()
    p = start_stream(srv)
    v = open_viewer(f"{srv.ws}/ws/live")
    for r in recs[:15]:
        p.send(r)
    got = recv_n(v, 16)
    assert [frame_index(m) for m in got[1:]] == list(range(15))
    p.close()  # producer gone mid-GOP
    wait_for(lambda: not srv.app.state.server.hub.get("live").producer_connected, what="producer disconnect")
    assert recv_until_quiet(v, 0.3) == []  # the viewer stays connected, nothing sent
    assert srv.get("/api/streams/live")[1]["producer_connected"] is False
    # Reconnect with the same header, resuming mid-GOP (frame 15 is a P-frame).
    p = start_stream(srv)
    for r in recs[15:25]:
        p.send(r)
    got = recv_n(v, 5)
    # No header again (same header), and the viewer resumes at the next keyframe (20).
    assert [frame_index(m) for m in got] == [20, 21, 22, 23, 24] and is_key(got[0])
    p.close()
    # Reconnect with frame numbers starting over: accepted (restart), viewers resync at 0.
    p = start_stream(srv)
    for r in recs[:3]:
        p.send(r)
    assert [frame_index(m) for m in recv_n(v, 3)] == [0, 1, 2]
    p.close()
    # A different header: viewers receive it, then frames from the next keyframe.
    h2 = fake_header(views=3, size=32)
    p = start_stream(srv, header=h2)
    for i in range(3):
        p.send(fake_frame(i, views=3))
    got = recv_n(v, 4)
    assert kind(got[0]) == "H" and parse(got[0]).views == 3
    assert [frame_index(m) for m in got[1:]] == [0, 1, 2]
    p.close()
    v.close()


@pytest.mark.parametrize("token", [None, "wrong-token"])
def test_wrong_or_missing_token_refused(server, token):
    srv = server()
    p = open_producer(f"{srv.ws}/ingest/live", token=token)
    code, reason = close_of(p)
    assert code == 1008
    assert ("missing" if token is None else "wrong") in reason
    assert srv.app.state.server.hub.get("live") is None


def test_ingest_disabled_without_token(tmp_path):
    cfg = make_config(tmp_path, ingest_token=None)
    assert not cfg.ingest_enabled
    srv = ServerThread(cfg).start()
    try:
        code, reason = close_of(open_producer(f"{srv.ws}/ingest/live", token="anything"))
        assert code == 1008 and "disabled" in reason
    finally:
        srv.stop()


def test_latency_budget_from_the_command_line(tmp_path):
    """`tele360 serve --latency-budget-ms` sets the viewers' time budget (0: none, the
    fixed-rate system's plain queue); a budget outside 0..60000 ms is refused, naming it."""
    import argparse

    from tele360 import serve_cmds

    parser = argparse.ArgumentParser()
    serve_cmds.register(parser.add_subparsers())
    for given, want in ((["--latency-budget-ms", "0"], 0.0), (["--latency-budget-ms", "120"], 120.0), ([], 300.0)):
        args = parser.parse_args(["serve", "--data-dir", str(tmp_path), "--no-demo", *given])
        assert serve_cmds.build_config(args).latency_budget_ms == want
    with pytest.raises(ConfigError, match="latency budget must be 0..60000 ms"):
        ServerConfig(data_dir=tmp_path, latency_budget_ms=-5).validate()
    r = subprocess.run([sys.executable, "-m", "tele360", "serve", "--no-demo", "--latency-budget-ms", "1e6"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "latency budget" in r.stderr, r.stderr


def test_config_refuses_unsafe_ingest(tmp_path):
    with pytest.raises(ConfigError, match="TELE360_INGEST_TOKEN"):
        ServerConfig(data_dir=tmp_path, ingest=True).validate()
    with pytest.raises(ConfigError, match="loopback"):
        ServerConfig(data_dir=tmp_path, insecure_local_ingest=True, host="0.0.0.0").validate()
    assert ServerConfig(data_dir=tmp_path, insecure_local_ingest=True).validate().ingest_enabled
    cfg = ServerConfig.from_env({"TELE360_INGEST_TOKEN": "t", "TELE360_DATA_DIR": str(tmp_path)}, port=9)
    assert cfg.ingest_token == "t" and cfg.ingest_enabled and cfg.port == 9 and cfg.data_dir == tmp_path
    # the CLI says what to do
    r = subprocess.run([sys.executable, "-m", "tele360", "serve", "--host", "0.0.0.0", "--insecure-local-ingest",
                        "--no-demo"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "loopback" in r.stderr
    r = subprocess.run([sys.executable, "-m", "tele360", "serve", "--ingest", "--no-demo"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})
    assert r.returncode != 0 and "TELE360_INGEST_TOKEN" in r.stderr and "--insecure-local-ingest" in r.stderr


def test_bad_records_refused_without_disturbing_viewers(server):
    srv = server(max_record_bytes=64 * 1024)
    header, recs = tiny_sequence()
    # A frame before any header is refused.
    p = open_producer(f"{srv.ws}/ingest/live")
    p.send(recs[0])
    assert "header" in errors_of(p, 1)[0]["error"]
    p.send(header.to_bytes())
    wait_for(lambda: srv.app.state.server.hub.get("live") is not None)
    v = open_viewer(f"{srv.ws}/ws/live")
    for r in recs[:5]:
        p.send(r)
    assert [frame_index(m) for m in recv_n(v, 6)[1:]] == [0, 1, 2, 3, 4]
    corrupt = bytearray(recs[5])
    corrupt[-1] ^= 0xFF  # checksum mismatch
    oversized = envelope(KIND_HEADER, b"x")[:8] + (10 ** 8).to_bytes(4, "little") + b"\0" * 8  # declares 100 MB
    p.send(b"not a record at all")
    p.send(bytes(corrupt))
    p.send(oversized)
    p.send(recs[3])  # out of order: 3 after 4
    p.send(fake_frame(5, views=3))  # wrong view count
    p.send("a text message")
    p.send(recs[5] + recs[6])  # two records in one message
    errs = errors_of(p, 7)
    kinds = [e["kind"] for e in errs]
    assert kinds[:3] == ["CorruptRecord", "CorruptRecord", "RecordTooLarge"]
    assert kinds[3] == "OutOfOrderRecord" and errs[3]["frame"] == 3
    assert errs[4]["frame"] == 5 and "views" in errs[4]["error"]
    assert "text" in errs[5]["error"] and "one record" in errs[6]["error"]
    assert recv_until_quiet(v, 0.3) == []  # viewers saw none of it
    for r in recs[5:10]:  # the producer goes on
        p.send(r)
    assert [frame_index(m) for m in recv_n(v, 5)] == [5, 6, 7, 8, 9]
    # A message over the WebSocket limit closes the producer with 1009 ...
    p.send(b"\0" * (80 * 1024))
    code, _ = close_of(p)
    assert code == 1009
    # ... and nothing else: the viewer is still connected and the stream goes on.
    p = start_stream(srv)
    for r in recs[10:12]:
        p.send(r)
    assert [frame_index(m) for m in recv_n(v, 2)] == [10, 11]
    p.close()
    v.close()


def test_recording_survives_sigkill_mid_write(tmp_path):
    header, recs = tiny_sequence()
    srv = ServerProcess("--no-demo", "--record", "--ingest-token", TOKEN, "--data-dir", str(tmp_path), "--no-progress")
    try:
        p = open_producer(f"{srv.ws}/ingest/rec")
        p.send(header.to_bytes())
        wait_for(lambda: http_json(f"{srv.http}/api/streams/rec")[0] == 200, what="the stream")
        v = open_viewer(f"{srv.ws}/ws/rec")
        viewer = Collector(v)
        viewer.start()
        stop = threading.Event()
        sent = []

        def pump():
            try:
                for i in range(10_000):
                    if stop.is_set():
                        return
                    r = recs[i % len(recs)]
                    if i and i % len(recs) == 0:
                        p.send(header.to_bytes())  # loop: same header, numbers start over (new file)
                    p.send(r)
                    sent.append(r)
                    time.sleep(1 / 120)
            except Exception:  # noqa: BLE001 - the server dies under us
                return

        t = threading.Thread(target=pump, daemon=True)
        t.start()
        wait_for(lambda: len(viewer.frames()) >= 25, timeout=60, what="25 frames through the server")
        srv.kill()  # SIGKILL while the producer is still sending
        stop.set()
        t.join(5)
        viewer.stop()
    finally:
        srv.kill()
    files = sorted((tmp_path / "recordings").glob("*.t360"))
    assert files, "no recording written"
    seen = viewer.frames()
    got = []
    for f in files:
        with RecordingReader(f) as r:  # no index on disk (killed): rebuilt by a scan
            assert r.header == header
            assert not r.report.damaged
            got.extend(r.raw_at(i) for i in range(len(r)))
    # Every record the viewer received had been written (and flushed) before it was sent.
    assert got[:len(seen)] == seen
    assert got == sent[:len(got)]


def test_graceful_shutdown_closes_recordings_and_viewers(tmp_path):
    import signal

    header, recs = tiny_sequence()
    srv = ServerProcess("--no-demo", "--record", "--ingest-token", TOKEN, "--data-dir", str(tmp_path), "--no-progress")
    try:
        p = open_producer(f"{srv.ws}/ingest/x")
        p.send(header.to_bytes())
        wait_for(lambda: http_json(f"{srv.http}/api/streams/x")[0] == 200, what="the stream")
        v = open_viewer(f"{srv.ws}/ws/x")
        for r in recs[:15]:
            p.send(r)
        recv_n(v, 16)
        srv.kill(signal.SIGTERM)
        assert close_of(v, 20)[0] in (1001, 1012)
    finally:
        srv.kill()
    (rec,) = (tmp_path / "recordings").glob("*.t360")
    assert (rec.parent / (rec.name + ".idx")).is_file()  # closed properly: index written
    with RecordingReader(rec) as r:
        assert r.report.clean and len(r) == 15


# ---- viewer checks ----------------------------------------------------------------------
def test_origin_check(server):
    srv = server(allowed_origins=["https://viewer.example"])
    start_stream(srv)
    code, reason = close_of(open_viewer(f"{srv.ws}/ws/live", origin="https://evil.example"))
    assert code == 1008 and "origin" in reason
    for ok in (f"http://127.0.0.1:{srv.port}", "http://localhost:5173", "https://viewer.example", None):
        v = open_viewer(f"{srv.ws}/ws/live", origin=ok)
        assert kind(v.recv(timeout=30)) == "H", ok
        v.close()
    cfg = ServerConfig()
    assert origin_allowed("http://tele360.lan:8360", "tele360.lan:8360", cfg)
    assert not origin_allowed("http://tele360.lan:9999", "tele360.lan:8360", cfg)
    assert not origin_allowed("null", "x", cfg)


def test_stream_name_validation(server, tmp_path):
    srv = server()
    for bad in ("a.b", "x" * 65, "..", "a%20b"):
        code, reason = close_of(open_viewer(f"{srv.ws}/ws/{bad}"))
        assert code == 4400 and "invalid stream name" in reason, bad
        code, _ = close_of(open_producer(f"{srv.ws}/ingest/{bad}"))
        assert code == 4400, bad
    code, reason = close_of(open_viewer(f"{srv.ws}/ws/nosuch"))
    assert code == 4404 and "nosuch" in reason
    # Recording names cannot escape the recordings folder.
    secret = tmp_path / "secret.t360"
    write_tiny_recording(secret, frames=5)
    for bad in ("..%2Fsecret", "%2E%2E%2Fsecret", "..", "a.b"):
        status, _ = srv.post(f"/api/recordings/{bad}/open", {})
        assert status in (400, 404), bad
    assert srv.app.state.server.hub.get("secret") is None
    with pytest.raises(ValueError):
        recording_path(tmp_path / "recordings", "../secret")
    assert srv.get("/api/streams/a.b/stats")[0] == 400
    assert srv.get("/view/a.b")[0] == 400


def test_max_viewers(server):
    srv = server(max_viewers_per_stream=2)
    start_stream(srv)
    a, b = open_viewer(f"{srv.ws}/ws/live"), open_viewer(f"{srv.ws}/ws/live")
    wait_for(lambda: len(srv.app.state.server.hub.get("live").viewers) == 2)
    code, reason = close_of(open_viewer(f"{srv.ws}/ws/live"))
    assert code == 1013 and "try again later" in reason
    a.close()
    wait_for(lambda: len(srv.app.state.server.hub.get("live").viewers) == 1)
    c = open_viewer(f"{srv.ws}/ws/live")
    assert kind(c.recv(timeout=30)) == "H"
    b.close()
    c.close()


def test_decoded_viewer_gets_server_decoded_records(server):
    srv = server()
    header, recs = tiny_sequence()
    p = start_stream(srv)
    v = open_viewer(f"{srv.ws}/ws/live?decoded=1")
    h = parse(v.recv(timeout=30))
    assert isinstance(h, StreamHeader) and h.extra.get("delivery") == "decoded"
    for r in recs[:12]:
        p.send(r)
        time.sleep(1 / 30)  # live rate (a decoder that falls behind drops whole GOPs)
    got = [parse(m) for m in recv_n(v, 3, timeout=30)]
    assert all(isinstance(g, DecodedRecord) for g in got)
    assert got[0].keyframe and [g.frame_index for g in got] == list(range(got[0].frame_index, got[0].frame_index + 3))
    p.close()
    v.close()


def test_api_streams_and_stats(server):
    srv = server()
    header, recs = tiny_sequence()
    p = start_stream(srv)
    v = open_viewer(f"{srv.ws}/ws/live")
    wait_for(lambda: len(srv.app.state.server.hub.get("live").viewers) == 1)
    t0 = time.monotonic()
    for i, r in enumerate(recs):  # at 60 fps, on a schedule (a late sleep does not slow the rest)
        p.send(r)
        time.sleep(max(0.0, t0 + (i + 1) / 60 - time.monotonic()))
    recv_n(v, 1 + len(recs))
    status, streams = srv.get("/api/streams")
    assert status == 200 and [s["id"] for s in streams] == ["live"]
    s = streams[0]
    assert (s["source"], s["codec"], s["views"], s["tile_width"], s["tile_height"], s["fps"]) == \
        ("ingest", "hevc", 2, 64, 64, 30.0)
    assert s["viewers"] == 1 and s["producer_connected"] is True and s["profile"] == "tiny"
    assert s["bitrate_bps"] > 0 and s["target_bitrate_bps"] is None  # measured rate; constant-QP stream
    status, st = srv.get("/api/streams/live/stats")
    assert status == 200
    assert st["frames_in"] == len(recs) and st["last_frame_index"] == len(recs) - 1
    assert 10 < st["ingest_fps"] < 80 and st["bitrate_bps"] > 0  # sent at 60 fps (slower on a stalled machine)
    assert st["viewers"][0]["sent"] == 1 + len(recs) and st["viewers"][0]["dropped"] == 0
    lat = st["server_latency_ms"]
    assert lat["samples"] == len(recs) and 0 <= lat["p50"] <= lat["p99"] < 1000  # ms; a fraction of one here
    assert st["producer"]["records"] == len(recs)
    assert srv.get("/api/streams/nosuch/stats")[0] == 404
    status, health = srv.get("/healthz")
    assert status == 200 and health["ok"] is True and health["streams"] == 1
    assert srv.get("/openapi.json")[0] == 200 and srv.get("/docs")[0] == 200
    assert srv.get("/api/server")[1]["max_viewers_per_stream"] == 64
    p.close()
    v.close()


# ---- server sources ---------------------------------------------------------------------
def test_demo_source_serves_frames_and_caches(tmp_path):
    cfg = make_config(tmp_path, demo=True, demo_profile="tiny", demo_frames=12)
    srv = ServerThread(cfg).start()
    try:
        v = open_viewer(f"{srv.ws}/ws/demo")  # waits while the demo encodes
        recv_n(v, 1, timeout=30)
        # the first start serves the best rung, then the ladder (its viewers reconnect once)
        wait_for(lambda: srv.app.state.server.sources["demo"].info.get("ladder") == "ready", timeout=60)
        v.close()
        v = open_viewer(f"{srv.ws}/ws/demo?rung=0")  # (pinned: no rung switch headers in between)
        h = parse(v.recv(timeout=30))
        assert isinstance(h, StreamHeader) and h.profile == "tiny" and h.codec == "hevc" and h.views == 2
        assert h.extra["audio"]["codec"] == "opus"
        recs = []  # the frames; the demo's sound (docs/AUDIO.md) comes beside them, a joiner's first
        while len(recs) < 14:
            r = parse(v.recv(timeout=30))
            if not isinstance(r, AudioRecord):
                recs.append(r)
        assert all(isinstance(r, FrameRecord) for r in recs) and recs[0].keyframe
        # capture timestamps are the send time (so viewer latency is meaningful)
        assert abs(recs[-1].timestamp - time.time()) < 2.0
        # looping: 12 frames then it starts over at the keyframe
        idx = [r.frame_index for r in recs]
        assert 0 in idx[1:] or idx == sorted(idx)
        desc = srv.get("/api/streams/demo")[1]
        assert desc["source"] == "demo" and desc["frame_count"] == 12 and desc["startup"]["cache"] == "miss"
        assert desc["startup"]["first_frame_published_s"] < 60
        v.close()
    finally:
        srv.stop()
    name, _ = demo_cache_key(cfg)
    assert (tmp_path / "demo" / f"{name}.t360").is_file()
    assert not list((tmp_path / "demo").glob(".*tmp*"))
    srv = ServerThread(make_config(tmp_path, demo=True, demo_profile="tiny", demo_frames=12)).start()
    try:
        wait_for(lambda: srv.app.state.server.sources["demo"].state == "ready", timeout=60)
        assert srv.get("/api/streams/demo")[1]["startup"]["cache"] == "hit"
        # a different setting is a different cache entry
        assert demo_cache_key(make_config(tmp_path, demo_profile="tiny", demo_frames=12, demo_codec="vp9"))[0] != name
    finally:
        srv.stop()


def test_killed_demo_encode_leaves_no_cache_entry(tmp_path):
    cfg = make_config(tmp_path, demo=True, demo_profile="tiny", demo_frames=10)

    def boom(frac):
        if frac >= 0.5:
            raise KeyboardInterrupt("killed mid-encode")

    with pytest.raises(KeyboardInterrupt):
        ensure_demo_recording(cfg, boom)
    assert list((tmp_path / "demo").iterdir()) == []
    path, info = ensure_demo_recording(cfg)
    assert info["cache"] == "miss" and len(RecordingReader(path)) == 10
    assert ensure_demo_recording(cfg)[1]["cache"] == "hit"


def test_recording_playback_with_controls(server, tmp_path):
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    srv = server(recordings=[rec])
    v = open_viewer(f"{srv.ws}/ws/clip")
    assert kind(v.recv(timeout=30)) == "H"
    first = recv_n(v, 3)
    assert srv.get("/api/streams")[1][0]["frame_count"] == 40
    st = srv.post("/api/streams/clip/control", {"action": "pause"}, headers=AUTH)[1]
    assert st["state"] == "paused"
    recv_through(v, lambda: srv.get("/api/streams/clip/control")[1]["frame_index"],
                 last_read=first[-1])  # the frames sent before the pause
    shown = srv.get("/api/streams/clip/control")[1]["frame_index"]
    time.sleep(0.3)  # (an observation window: nothing may move in it)
    assert srv.get("/api/streams/clip/control")[1]["frame_index"] == shown  # paused: nothing moves
    assert recv_until_quiet(v, 0.2) == []
    # seek 25: from the keyframe at or before it (20) up to it, then stay paused there
    st = srv.post("/api/streams/clip/control", {"action": "seek", "frame": 25}, headers=AUTH)[1]
    assert st["frame_index"] == 25 and st["state"] == "paused"
    got = recv_through(v, 25)
    assert [frame_index(m) for m in got] == [20, 21, 22, 23, 24, 25] and is_key(got[0])
    # step: one frame
    st = srv.post("/api/streams/clip/control", {"action": "step"}, headers=AUTH)[1]
    assert st["frame_index"] == 26
    assert [frame_index(m) for m in recv_through(v, 26)] == [26]
    # a late joiner while paused sees the shown frame (its GOP)
    late = open_viewer(f"{srv.ws}/ws/clip")
    assert [frame_index(m) for m in recv_through(late, 26)[1:]] == [20, 21, 22, 23, 24, 25, 26]
    late.close()
    # play: frames flow again at the stream rate
    srv.post("/api/streams/clip/control", {"action": "play"}, headers=AUTH)
    got = recv_n(v, 5)
    assert [frame_index(m) for m in got] == [27, 28, 29, 30, 31]
    assert srv.post("/api/streams/clip/control", {"action": "seek"}, headers=AUTH)[0] == 400
    assert srv.post("/api/streams/clip/control", {"action": "rewind"}, headers=AUTH)[0] == 422
    v.close()


def test_recording_of_live_stream_and_reopen(server, tmp_path):
    srv = server()
    header, recs = tiny_sequence()
    p = open_producer(f"{srv.ws}/ingest/show?record=1")
    p.send(header.to_bytes())
    for r in recs[:20]:
        p.send(r)
    p.close()
    wait_for(lambda: srv.get("/api/recordings")[1], what="a recording")
    name = srv.get("/api/recordings")[1][0]["name"]
    wait_for(lambda: not srv.app.state.server.recorders, what="recorder closed")
    with RecordingReader(tmp_path / "recordings" / f"{name}.t360") as r:
        assert r.report.clean and [r.raw_at(i) for i in range(len(r))] == list(recs[:20])
    status, desc = srv.post(f"/api/recordings/{name}/open", {})
    assert status == 200 and desc["frame_count"] == 20
    v = open_viewer(f"{srv.ws}/ws/{name}")
    assert kind(v.recv(timeout=30)) == "H" and is_key(v.recv(timeout=30))
    assert srv.post(f"/api/recordings/{name}/open", {})[0] == 409
    v.close()


def test_pages_render(server):
    srv = server(recordings=[])
    start_stream(srv)
    status, html = srv.get("/")
    assert status == 200 and "/view/live" in html
    status, html = srv.get("/view/live")
    assert status == 200 and 'type="module"' in html and "/static/web/main.js" in html
    cfg = json.loads(html.split('id="tele360-config">', 1)[1].split("</script>", 1)[0])
    assert cfg["stream"] == "live" and cfg["ws"] == "/ws/live" and cfg["header"]["views"] == 2
    assert srv.get("/view/nosuch")[0] == 404
    import urllib.request

    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    for rel, url, ctype in (("web/main.js", "/static/web/main.js", "javascript"),
                            ("shaders/glsl/splat.vert", "/static/shaders/glsl/splat.vert", "text/plain")):
        if (ROOT / rel).is_file():
            with opener.open(srv.http + url, timeout=10) as r:
                assert r.status == 200 and ctype in r.headers["content-type"]
                assert r.read() == (ROOT / rel).read_bytes()


def test_push_cli(server, tmp_path):
    srv = server()
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    r = subprocess.run([sys.executable, "-m", "tele360", "push", str(rec), f"{srv.ws}/ingest/pushed",
                        "--token", TOKEN, "--fps", "200"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "sent 20 frames" in r.stdout and "0 refused" in r.stdout
    st = srv.get("/api/streams/pushed/stats")[1]
    assert st["frames_in"] == 20 and st["producer_connected"] is False
    r = subprocess.run([sys.executable, "-m", "tele360", "push", str(rec), f"{srv.ws}/ingest/pushed",
                        "--token", "nope"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})
    assert r.returncode == 4 and "1008" in r.stderr and "wrong ingest token" in r.stderr  # network error


def test_openapi_documents_every_json_answer(tmp_path):
    """/docs documents every answer: each route's success response declares a schema (a
    response model), not FastAPI's empty placeholder."""
    from server.app import create_app

    spec = create_app(make_config(tmp_path)).openapi()
    missing = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            ok = {c: r for c, r in op.get("responses", {}).items() if c.startswith("2")}
            assert ok, f"{method.upper()} {path}: no success response documented"
            for code, r in ok.items():
                schema = r.get("content", {}).get("application/json", {}).get("schema") or {}
                if not ({"$ref", "type", "properties", "anyOf", "allOf"} & set(schema)):
                    missing.append(f"{method.upper()} {path} {code}")
    assert not missing, f"answers without a response model: {missing}"
