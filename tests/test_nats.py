"""Origin and edge servers over a real 3-node NATS cluster (nats-server processes on
loopback, started here from deploy/nats/cluster-node.conf), real `tele360 serve` processes,
a real producer and real WebSocket viewers; tiny profile (2 views 64x64, GOP 10)."""
from __future__ import annotations

import subprocess
import sys
import time

from concurrent.futures import ThreadPoolExecutor

import pytest

from tests.support.nats_cluster import FailoverViewer, NatsCluster
from tests.support.servers import (
    ROOT, ServerProcess, close_code_of, fake_frame, fake_header, frame_index, http_json, is_key, kind,
    open_producer, open_viewer, raw_handshake, recv_n, send_message_of, tiny_sequence, write_tiny_recording,
)
from tests.support.waiting import wait_for

pytestmark = pytest.mark.timeout(90)
GOP = 10


@pytest.fixture(scope="module")
def nats_cluster():
    c = NatsCluster(3).start()
    yield c
    c.stop()


@pytest.fixture(scope="module")
def looping_rec(tmp_path_factory):
    """40 frames of the tiny profile, GOP 10: the origin loops it, the SIGKILL test pushes it."""
    return write_tiny_recording(tmp_path_factory.mktemp("rec") / "tiny.t360", frames=40, gop=GOP)


@pytest.fixture(scope="module")
def looping(nats_cluster, looping_rec, tmp_path_factory):
    """Origin (a looping tiny recording) and two edges, shared by the tests below in file
    order (the last one kills edge 1). The origin and edge 1 are given node 1 only (they
    learn the other nodes from the cluster, as NATS clients do); edge 2 all three."""
    d = tmp_path_factory.mktemp("looping")
    only = nats_cluster.url(nodes=[0])
    args = [("--nats", only, "--no-demo", "--data-dir", str(d / "origin"), "--recording", str(looping_rec)),
            ("--nats", only, "--edge", "--edge-name", "e1", "--data-dir", str(d / "e1")),
            ("--nats", nats_cluster.url(), "--edge", "--edge-name", "e2", "--data-dir", str(d / "e2"))]
    with ThreadPoolExecutor(3) as ex:
        futures = [ex.submit(ServerProcess, *a) for a in args]
    started = [f.result() for f in futures if f.exception() is None]
    try:
        if len(started) < 3:
            raise next(f.exception() for f in futures if f.exception() is not None)
        for srv in started[1:]:
            wait_for(lambda: stream_listed(srv, "tiny"), what="stream listed")
        yield started
    finally:
        for p in started:
            p.kill()


@pytest.fixture
def procs():
    started: list[ServerProcess] = []

    def start(*argsets) -> list[ServerProcess]:
        with ThreadPoolExecutor(len(argsets)) as ex:  # Python start-up dominates: in parallel
            futures = [ex.submit(ServerProcess, *a) for a in argsets]
        errors = [f.exception() for f in futures if f.exception() is not None]
        started.extend(f.result() for f in futures if f.exception() is None)
        if errors:
            raise errors[0]  # (the others are killed at teardown)
        return [f.result() for f in futures]

    yield start
    for p in started:
        p.kill()


def origin_args(c, tmp_path, *extra):
    return ("--nats", c.url(), "--no-demo", "--data-dir", str(tmp_path / "origin"), *extra)


def edge_args(c, tmp_path, name):
    return ("--nats", c.url(), "--edge", "--edge-name", name, "--data-dir", str(tmp_path / name))


def stream_listed(srv, sid):
    st, body = http_json(f"{srv.http}/api/streams")
    return st == 200 and any(s["id"] == sid for s in body)


def feed_live(edge, sid):
    """The edge is subscribed to stream ``sid`` on NATS and past its JetStream catch-up."""
    st, body = http_json(f"{edge.http}/api/cluster")
    return st == 200 and (body["self"]["feeds"].get(sid) or {}).get("live") is True


def frames_of(msgs):
    return [m for m in msgs if kind(m) in "FD"]


def lost_frames(frames, period: int) -> int:
    """Frames missing between consecutive frame indices of a looping recording of ``period``."""
    idx = [frame_index(m) for m in frames]
    return sum((b - a - 1) % period for a, b in zip(idx, idx[1:]))


# ---- records, late join, stream list, viewer counts -------------------------------------------
def test_edges_relay_byte_identical_records_and_late_join_starts_at_keyframe(nats_cluster, procs, tmp_path):
    header, recs = tiny_sequence(40, GOP)
    origin, e1, e2 = procs(origin_args(nats_cluster, tmp_path, "--insecure-local-ingest"),
                           edge_args(nats_cluster, tmp_path, "e1"), edge_args(nats_cluster, tmp_path, "e2"))
    prod = open_producer(f"{origin.ws}/ingest/live", token=None)
    prod.send(header.to_bytes())
    for srv in (e1, e2):  # the stream list comes from the t360_streams bucket
        wait_for(lambda: stream_listed(srv, "live"), what="stream listed at the edge")
    at_origin = open_viewer(f"{origin.ws}/ws/live")
    v1 = open_viewer(f"{e1.ws}/ws/live")
    wait_for(lambda: feed_live(e1, "live"), what="edge 1's feed (it subscribes on its first viewer)")
    for i, r in enumerate(recs):
        prod.send(r)
        time.sleep(1 / 30)
        if i == 15:  # mid-GOP: e2's first viewer joins now, the stream started 16 frames ago
            v2 = open_viewer(f"{e2.ws}/ws/live")
    got_origin = recv_n(at_origin, 1 + len(recs))
    got1 = recv_n(v1, 1 + len(recs))
    assert got_origin[0] == header.to_bytes()
    assert got1 == got_origin, "edge records differ from the origin's"
    assert got1[1:] == list(recs)  # byte-identical, in order, none lost
    first = recv_n(v2, 2)
    assert first[0] == header.to_bytes()
    assert kind(first[1]) == "F" and is_key(first[1]), "late join at an edge must start at a keyframe"
    k = frame_index(first[1])
    assert k == 10  # the keyframe of the GOP frame 15 belongs to: at most one GOP back
    rest = recv_n(v2, len(recs) - k - 1)
    assert [first[1], *rest] == list(recs[k:])
    st, stats = http_json(f"{e2.http}/api/streams/live/stats")
    assert stats["cluster"]["feed"]["replayed"] > 0, "the late join was not served from JetStream"
    # per-edge viewer counts in the t360_edges bucket, visible from any server
    st, cl = wait_for(lambda: (lambda r: r if r[1]["edges"].get("e2", {}).get("viewers", {}).get("live") == 1
                                          and r[1]["edges"].get("e1", {}).get("viewers", {}).get("live") == 1 else None)(
        http_json(f"{origin.http}/api/cluster")), what="viewer counts in KV")
    assert cl["total_viewers"] == 2
    # the last viewer leaving unsubscribes the edge
    v1.close()
    wait_for(lambda: http_json(f"{e1.http}/api/cluster")[1]["self"]["feeds"] == {}, timeout=60,
             what="edge unsubscribed after its last viewer left")
    for ws in (prod, at_origin, v2):
        ws.close()
    records_over_a_megabyte(origin, e2)
    sound_reaches_the_edges(origin, e1)
    a_ladder_adapts_at_the_edge(origin, e2)


def stream_at_edge(origin, edge, sid: str):
    """A producer of stream ``sid`` at the origin (its header sent) and a viewer of it at the
    edge, once the edge's feed is live: (header, producer, viewer)."""
    header = fake_header()
    prod = open_producer(f"{origin.ws}/ingest/{sid}", token=None)
    prod.send(header.to_bytes())
    wait_for(lambda: stream_listed(edge, sid), what="stream listed")
    v = open_viewer(f"{edge.ws}/ws/{sid}")
    wait_for(lambda: feed_live(edge, sid), what="the edge's feed (it subscribes on its first viewer)")
    return header, prod, v


def sound_reaches_the_edges(origin, edge):
    """Audio records (docs/AUDIO.md) cross NATS on their own subject: an edge viewer gets
    every one, byte for byte and in order, also those sent before any keyframe (the sound
    never waits for one), and a viewer joining later gets the last second of it at once."""
    from viewer_py.format.records import AudioRecord

    header, prod, v = stream_at_edge(origin, edge, "snd")
    t0 = time.time()
    sound = [AudioRecord(i, t0 + i * 0.02, 1, 960, b"\xfc" + bytes([i]) * 30).to_bytes() for i in range(20)]
    for a in sound[:10]:  # before the first frame
        prod.send(a)
    prod.send(fake_frame(0))
    for a in sound[10:]:
        prod.send(a)
    got = recv_n(v, 1 + 1 + len(sound), timeout=60)
    assert got[0] == header.to_bytes()
    assert [m for m in got if kind(m) == "A"] == sound, "the edge's viewer did not get the sound as sent"
    late = open_viewer(f"{edge.ws}/ws/snd")  # the stream's last second of sound, at once
    first = recv_n(late, 2 + len(sound), timeout=60)
    assert [m for m in first if kind(m) == "A"] == sound
    for ws in (prod, v, late):
        ws.close()


def a_ladder_adapts_at_the_edge(origin, edge):
    """A ladder stream crosses NATS as ladder records (its MSB once) and the edge picks each
    of its viewers' rung itself (docs/SCALING.md "Ladders at the edge"): a viewer pinned with
    ?rung=1 gets exactly rung 1's frames after rung 1's header, an unpinned one starts at the
    lowest rung under the edge's own controller, and the edge's stats show both."""
    from tests.support.records import ladder_header, ladder_record
    from viewer_py.format.records import parse_record

    header = ladder_header()
    prod = open_producer(f"{origin.ws}/ingest/lad", token=None)
    prod.send(header.to_bytes())
    wait_for(lambda: stream_listed(edge, "lad"), what="the ladder stream listed at the edge")
    pinned = open_viewer(f"{edge.ws}/ws/lad?rung=1")
    wait_for(lambda: feed_live(edge, "lad"), what="the edge's feed of the ladder stream")
    auto = open_viewer(f"{edge.ws}/ws/lad")
    wait_for(lambda: len(http_json(f"{edge.http}/api/streams/lad/stats")[1]["viewers"]) == 2,
             what="both viewers at the edge")
    for i in range(9):
        prod.send(ladder_record(i))
    got = [parse_record(m)[0] for m in recv_n(pinned, 1 + 9, timeout=60)]
    assert got[0].extra["rung"] == 1 and got[0].extra["ladder"] == header.extra["ladder"], got[0].extra
    assert [f.frame_index for f in got[1:]] == list(range(9))
    assert all(f.lsb == b"L%d-rung1" % f.frame_index and f.msb == b"M%d" % f.frame_index for f in got[1:])
    first = [parse_record(m)[0] for m in recv_n(auto, 2, timeout=60)]
    assert first[0].extra["rung"] == 2 and first[1].lsb == b"L0-rung2", (first[0].extra, first[1].lsb)
    st, stats = http_json(f"{edge.http}/api/streams/lad/stats")
    pins = sorted((v["rung"], v["adaptation"]["pinned"]) for v in stats["viewers"])
    assert pins == [(1, 1), (2, None)], pins
    for c in (pinned, auto, prod):
        c.close()


def records_over_a_megabyte(origin, edge):
    """One record = one NATS message: the shipped config's 8 MB max_payload carries records
    over NATS's 1 MB default; the origin refuses at ingest what NATS could not carry."""
    header, prod, v = stream_at_edge(origin, edge, "big")
    big = [fake_frame(0, au_bytes=900_000), fake_frame(1, au_bytes=700_000)]  # 1.8 and 1.4 MB
    for r in big:
        prod.send(r)
    got = recv_n(v, 3, timeout=60)
    assert got[0] == header.to_bytes() and got[1:] == big
    # 9 MB: over the 8 MB NATS payload. The server closes as soon as the frame header
    # arrives, while a client library may still be sending (and then read a reset instead of
    # the close frame): send it by hand and read the close frame off the raw socket.
    prod.close()
    s, status = raw_handshake(origin.port, "/ingest/big")
    assert b" 101 " in status, status
    send_message_of(s, 9_000_148)
    assert close_code_of(s) == 1009  # as any record over a server's limit
    s.close()
    p2 = open_producer(f"{origin.ws}/ingest/big", token=None)  # the stream and its viewer stay
    p2.send(header.to_bytes())
    key = fake_frame(10)  # (after a reconnect viewers resume at a keyframe)
    p2.send(key)
    assert recv_n(v, 1, timeout=60)[0] == key
    for ws in (p2, v):
        ws.close()


def test_server_decoding_runs_once_at_the_origin(looping):
    origin, e1, e2 = looping
    d1, d2 = open_viewer(f"{e1.ws}/ws/tiny?decoded=1"), open_viewer(f"{e2.ws}/ws/tiny?decoded=1")
    m1, m2 = recv_n(d1, 25, timeout=30), recv_n(d2, 25, timeout=30)
    for m in (m1, m2):
        assert kind(m[0]) == "H" and b'"delivery":"decoded"' in m[0]
        f = frames_of(m)
        assert f and all(kind(x) == "D" for x in f) and is_key(f[0])
    common = sorted(set(frames_of(m1)) & set(frames_of(m2)), key=frame_index)
    assert len(common) >= 5  # the same decoded bytes reach both edges
    st, ost = http_json(f"{origin.http}/api/streams/tiny/stats")
    assert ost["server_decoder"]["running"]  # decoded at the origin ...
    for srv in (e1, e2):  # ... and at no edge
        st, es = http_json(f"{srv.http}/api/streams/tiny/stats")
        assert es["server_decoder"]["decoded_at"] == "origin"
        assert es["server_decoder"]["feed"]["applied"] > 0
    d1.close()
    d2.close()
    # WebRTC at an edge: the same hub, the same records (data channel, aiortc on loopback)
    from viewer_py.transport.webrtc_client import iter_webrtc_records

    ws = open_viewer(f"{e1.ws}/ws/tiny")
    it = iter_webrtc_records(e1.http, "tiny", max_records=15, timeout=30)
    try:
        rtc = list(it)
    finally:
        it.close()
    got_ws = recv_n(ws, 60)
    ws.close()
    assert rtc[0] == got_ws[0]  # the same header
    assert is_key(rtc[1]) and set(frames_of(rtc)) & set(frames_of(got_ws)), "WebRTC records differ from the WebSocket's"


# ---- faults ---------------------------------------------------------------------------------
def test_sigkill_one_nats_node_stream_continues_at_both_edges(nats_cluster, looping):
    origin, e1, e2 = looping
    node = 0  # the one the origin and edge 1 were given: both must reconnect elsewhere
    viewers = [FailoverViewer([f"{srv.ws}/ws/tiny"]) for srv in (e1, e2)]
    for v in viewers:
        v.start()
    wait_for(lambda: all(len(v.frames()) > 20 for v in viewers), what="frames at both edges")
    t_kill = time.monotonic()
    nats_cluster.kill(node)
    try:
        wait_for(lambda: all(len(v.frames(t_kill + 1.0)) >= 30 for v in viewers), timeout=20,
                 what="the stream continuing at both edges after a NATS node died")
        lost = []
        for v in viewers:
            fr = [m for t, i, m in v.frames() if t_kill - 1.0 <= t]
            lost.append(lost_frames(fr, 40))
            assert not v.disconnects, "viewers must keep their connection through a NATS node failure"
        print(f"\nNATS node n{node + 1} SIGKILLed: frames lost per edge viewer {lost} (GOP {GOP})")
        # Target: one GOP. The bound is the gap (the reconnect: ~0.3 s here, itself a GOP of
        # this tiny 10-frame GOP at 30 fps) plus the rest of its GOP; on a busy machine the
        # reconnect can take 2 s (60 frames), so allow that and a GOP.
        assert max(lost) <= 60 + GOP, f"lost {lost} frames (target: at most one GOP of {GOP})"
        for srv in (origin, e1):
            st, o = http_json(f"{srv.http}/api/cluster")
            assert o["self"]["nats"]["reconnects"] >= 1 and o["self"]["nats"]["connected"]
    finally:
        for v in viewers:
            v.stop()
        nats_cluster.start_node(node)
        nats_cluster.wait_ready()


def test_sigkill_an_edge_viewers_fail_over_to_the_other(looping):
    origin, e1, e2 = looping  # (the last test of the shared servers: edge 1 dies here)
    # the page gets the edge list (its own first): what the failover viewers are given here
    wait_for(lambda: f'"edges": ["{e1.http}", "{e2.http}"]' in http_json(f"{e1.http}/view/tiny")[1], timeout=60,
             what="the edge list in the page's config")
    viewers = [FailoverViewer([f"{e1.ws}/ws/tiny", f"{e2.ws}/ws/tiny"]) for _ in range(2)]
    for v in viewers:
        v.start()
    wait_for(lambda: all(len(v.frames()) > 10 for v in viewers), what="frames from edge 1")
    t_kill = time.monotonic()
    e1.kill()
    wait_for(lambda: all(any(i == 1 and is_key(m) for t, i, m in v.frames()) for v in viewers), timeout=60,
             what="viewers resumed on edge 2")
    for v in viewers:
        after = [(t, m) for t, i, m in v.msgs if i == 1]
        assert kind(after[0][1]) == "H"  # the new edge starts with the header ...
        first_frame = next(m for t, m in after if kind(m) == "F")
        assert is_key(first_frame)  # ... and a keyframe
        resumed = next(t for t, m in after if kind(m) == "F") - t_kill
        print(f"\nedge SIGKILLed: viewer resumed on the other edge from a keyframe after {resumed:.2f} s")
        assert resumed < 10.0  # ~0.3 s here: the viewer retries every 0.1 s, edge 2 replays the GOP
    for v in viewers:
        v.stop()


def test_sigkill_origin_edges_keep_viewers_and_resume(nats_cluster, procs, tmp_path, looping_rec):
    origin, e1, e2 = procs(origin_args(nats_cluster, tmp_path, "--insecure-local-ingest"),
                           edge_args(nats_cluster, tmp_path, "e1"), edge_args(nats_cluster, tmp_path, "e2"))

    def push(srv):
        return subprocess.Popen([sys.executable, "-m", "tele360", "push", str(looping_rec), f"{srv.ws}/ingest/live",
                                 "--loop"], cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    producer = push(origin)
    try:
        for srv in (e1, e2):
            wait_for(lambda: stream_listed(srv, "live"), what="stream listed")
        viewers = [FailoverViewer([f"{srv.ws}/ws/live"]) for srv in (e1, e2)]
        for v in viewers:
            v.start()
        wait_for(lambda: all(len(v.frames()) > 10 for v in viewers), what="frames at both edges")
        origin.kill()
        producer.wait(15)  # the producer's connection died with the origin

        def gone(srv):
            st, s = http_json(f"{srv.http}/api/streams/live")
            return st == 200 and s["producer_connected"] is False

        for srv in (e1, e2):  # the edges say so, and keep the stream and its viewers
            wait_for(lambda: gone(srv), timeout=60, what="edge reporting the producer gone")
        time.sleep(0.5)  # (an observation window: no viewer may be disconnected in it)
        assert all(not v.disconnects for v in viewers)
        t_back = time.monotonic()
        origin2, = procs(origin_args(nats_cluster, tmp_path, "--insecure-local-ingest"))
        producer = push(origin2)
        wait_for(lambda: all(v.frames(t_back) for v in viewers), timeout=60, what="viewers resuming")
        for v in viewers:
            assert not v.disconnects and len(v.connects) == 1, "viewers must resume without reconnecting"
            assert is_key(v.frames(t_back)[0][2]), "resume must start at a keyframe"
        for srv in (e1, e2):
            wait_for(lambda: http_json(f"{srv.http}/api/streams/live")[1]["producer_connected"], timeout=60,
                     what="producer back")
        for v in viewers:
            v.stop()
    finally:
        producer.kill()
        producer.wait(5)


def test_bad_nats_credentials_or_unreachable_nats_fail_fast(nats_cluster, tmp_path):
    def serve(*args):
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "tele360", "serve", "--port", "0", "--no-demo",
                            "--data-dir", str(tmp_path), *args], cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                           capture_output=True, text=True, timeout=30)
        return r.returncode, r.stderr, time.monotonic() - t0

    code, err, secs = serve("--nats", nats_cluster.url(password="wrong"))
    assert code == 2 and "refused our credentials" in err and "wrong" not in err, err
    assert secs < 15
    code, err, secs = serve("--nats", "nats://127.0.0.1:1", "--edge")
    assert code == 2 and "cannot reach NATS" in err, err
    assert secs < 15
    code, err, _ = serve("--edge")
    assert code == 2 and "--edge needs --nats" in err, err  # a bad setting: EXIT_USAGE (tele360/cli.py)


def test_cluster_settings_are_checked(tmp_path):
    from server.cluster.link import parse_servers, redact
    from server.config import ConfigError, ServerConfig

    assert parse_servers("nats://a:1, 127.0.0.1:2") == ["nats://a:1", "nats://127.0.0.1:2"]
    assert redact("nats://u:secret@h:1") == "nats://u:***@h:1"
    with pytest.raises(ValueError, match="expected nats://"):
        parse_servers("http://h:1")
    with pytest.raises(ConfigError, match="no port|expected nats://"):
        ServerConfig(data_dir=tmp_path, nats=["nats://h"]).validate()
    with pytest.raises(ConfigError, match="no sources of its own"):
        ServerConfig(data_dir=tmp_path, nats=["nats://h:1"], edge=True, recordings=[tmp_path / "a.t360"]).validate()
    with pytest.raises(ConfigError, match="no producers"):
        ServerConfig(data_dir=tmp_path, nats=["nats://h:1"], edge=True, ingest=True, ingest_token="t").validate()
    edge = ServerConfig(data_dir=tmp_path, nats=["nats://h:1"], edge=True, ingest_token="t").validate()
    assert not edge.demo and not edge.ingest_enabled  # edges relay; producers push to the origin
