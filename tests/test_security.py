"""Server hardening (issue 10): each numbered probe of the issue, against a real uvicorn
server on loopback. Every test here failed before its fix."""
from __future__ import annotations

import json
import logging
import os
import time

import numpy as np
import pytest

from server.config import ServerConfig
from viewer_py.format.recording import INDEX_DTYPE, RecordingReader, index_path
from viewer_py.format.records import parse_record

from .server_fixtures import (
    TOKEN, ServerThread, close_of, frame_index, kind, open_producer, open_viewer, recv_n, recv_until_quiet,
    tiny_sequence, wait_for, write_tiny_recording,
)

pytestmark = pytest.mark.timeout(90)
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def make_config(tmp_path, **kw) -> ServerConfig:
    base = dict(data_dir=tmp_path, ingest_token=TOKEN, demo=False, progress=False)
    base.update(kw)
    return ServerConfig(**base)


@pytest.fixture
def server(tmp_path):
    servers = []

    def make(**kw) -> ServerThread:
        s = ServerThread(make_config(tmp_path, **kw)).start()
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.stop()


def without_timestamp(data: bytes) -> bytes:
    """A frame record with its timestamp and CRC blanked (the player re-stamps both)."""
    b = bytearray(data)
    b[12:16] = b"\0" * 4
    b[24:32] = b"\0" * 8
    return bytes(b)


def damage(path, position: int, where: str) -> int:
    """Overwrite part of the record at file ``position`` (per its index row): ``payload``
    keeps the envelope, ``envelope`` hits the magic and length. Returns its frame index."""
    with RecordingReader(path) as r:
        row = r.index[position]
    off, n = int(row["offset"]), int(row["length"])
    with open(path, "r+b") as f:
        if where == "payload":
            start = off + 16 + 60
            f.seek(start)
            f.write(np.random.default_rng(1).bytes(min(4096, off + n - start)))
        else:
            f.seek(off)
            f.write(b"XXXX\xff\xff\xff\xff")
    return int(row["frame_index"])


def play_once(srv, name: str, n_frames: int) -> list[bytes]:
    v = open_viewer(f"{srv.ws}/ws/{name}")
    got = recv_until_quiet(v, quiet=1.0)
    v.close()
    return got


# ---- 2, 3: damaged records in an indexed recording ------------------------------------------
@pytest.mark.parametrize("where", ["payload", "envelope"])
def test_damaged_record_is_skipped_and_reported_not_restamped(server, tmp_path, caplog, where):
    path = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    assert index_path(path).exists()
    bad = damage(path, 15, where)
    _, originals = tiny_sequence(40, 10)
    by_index = {frame_index(r): r for r in originals}
    caplog.set_level(logging.WARNING, logger="tele360.server")
    srv = server(recordings=[path], loop_recordings=False)
    got = play_once(srv, "clip", 40)
    frames = [m for m in got if kind(m) == "F"]
    # nothing damaged went out with a fresh CRC: every frame sent is its original, re-stamped
    for m in frames:
        parse_record(m)
        assert without_timestamp(m) == without_timestamp(by_index[frame_index(m)]), frame_index(m)
    sent = [frame_index(m) for m in frames]
    assert bad not in sent
    assert sent[-1] == 39  # playback went on past the damaged record (3: the task did not die)
    assert 20 in sent and not any(bad < i < 20 for i in sent)  # viewers resumed at the next keyframe
    st = srv.get("/api/streams/clip/control")[1]
    assert st["damaged_records"] == 1 and st["state"] == "ended"
    assert st["damaged"][0]["position"] == 15 and "Record" in st["damaged"][0]["error"]
    assert any("damaged record skipped" in r.getMessage() for r in caplog.records)


def test_inspect_lists_damaged_records(tmp_path, capsys):
    from viewer_py.cli import main

    path = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    bad = damage(path, 15, "payload")
    assert main(["inspect", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert [d["frame_index"] for d in s["damaged_records"]] == [bad]
    assert "CorruptRecord" in s["damaged_records"][0]["error"]
    assert main(["inspect", str(path)]) == 0
    assert f"damaged record frame {bad}" in capsys.readouterr().out


# ---- 10: an index whose rows do not describe the file is rebuilt ------------------------------
@pytest.mark.parametrize("row_patch", [
    {"offset": 2 ** 60}, {"length": 2 ** 31}, {"offset": 3}, {"flags": 7}, {"length": 4},
])
def test_bad_index_rows_rebuild_the_index(server, tmp_path, row_patch):
    path = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    ip = index_path(path)
    data = bytearray(ip.read_bytes())
    rows = np.frombuffer(bytes(data[20:]), INDEX_DTYPE).copy()
    for k, v in row_patch.items():
        rows[7][k] = v
    ip.write_bytes(bytes(data[:20]) + rows.tobytes())
    with RecordingReader(path) as r:
        assert len(r) == 20 and all(r.raw_at(i) for i in range(20))
    ip.write_bytes(bytes(data[:20]) + rows.tobytes())  # (the reader above rewrote it)
    srv = server(recordings=[path], loop_recordings=False)
    frames = [m for m in play_once(srv, "clip", 20) if kind(m) == "F"]
    assert [frame_index(m) for m in frames] == list(range(20))


# ---- helpers: raw sockets (a Host header of our choosing, a frame header without its body) ---
def raw_handshake(port: int, path: str, host: str | None = None, origin: str | None = None,
                  headers: dict | None = None) -> tuple[object, bytes]:
    """(socket, status line) of a WebSocket upgrade sent by hand."""
    import base64
    import socket

    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    lines = [f"GET {path} HTTP/1.1", f"Host: {host or f'127.0.0.1:{port}'}", "Upgrade: websocket",
             "Connection: Upgrade", f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}",
             "Sec-WebSocket-Version: 13"]
    if origin:
        lines.append(f"Origin: {origin}")
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    resp = b""
    while b"\r\n\r\n" not in resp:
        chunk = s.recv(4096)
        if not chunk:
            break
        resp += chunk
    return s, resp.split(b"\r\n", 1)[0]


def send_message_of(s, n: int) -> int:
    """Send one binary WebSocket message declaring ``n`` payload bytes, streaming zeros
    until done or the server closes; returns the bytes sent."""
    import struct

    s.sendall(bytes([0x82, 0x80 | 127]) + struct.pack(">Q", n) + b"\0\0\0\0")  # masked with a zero key
    chunk = b"\0" * (1 << 20)
    sent = 0
    try:
        while sent < n:
            k = min(len(chunk), n - sent)
            s.sendall(chunk[:k])
            sent += k
    except OSError:
        pass
    return sent


def close_code_of(s) -> int | None:
    """Read server frames until the close frame; its code (None if the socket just ended)."""
    import struct

    buf = b""
    s.settimeout(5)
    while True:
        try:
            data = s.recv(1 << 16)
        except OSError:
            data = b""
        buf += data
        off = 0
        while len(buf) - off >= 2:  # walk the frames received so far
            op, n = buf[off] & 0x0F, buf[off + 1] & 0x7F
            head = 2
            if n == 126:
                if len(buf) - off < 4:
                    break
                n, head = struct.unpack(">H", buf[off + 2:off + 4])[0], 4
            elif n == 127:
                if len(buf) - off < 10:
                    break
                n, head = struct.unpack(">Q", buf[off + 2:off + 10])[0], 10
            if len(buf) - off < head + n:
                break
            if op == 8:
                return struct.unpack(">H", buf[off + head:off + head + 2])[0] if n >= 2 else None
            off += head + n
        if not data:
            return None


def proc_mem_kib(pid: int) -> dict:
    out = {}
    for line in open(f"/proc/{pid}/status"):
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            out[k] = int(v.split()[0])
    return out


# ---- 1: viewer messages are capped; unauthenticated clients cannot make the server hold much --
def test_viewer_messages_are_capped_and_memory_stays_bounded(tmp_path):
    import threading

    from .server_fixtures import ServerProcess

    rec = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    srv = ServerProcess("--no-demo", "--recording", str(rec), "--data-dir", str(tmp_path))
    try:
        pid = srv.proc.pid
        wait_for(lambda: "recording source ready" in "".join(srv.lines), what="recording ready")
        base = proc_mem_kib(pid)
        n_sockets, size = 8, 32 * 1024 * 1024
        socks = []
        for _ in range(n_sockets):
            s, status = raw_handshake(srv.port, "/ws/clip")
            assert b" 101 " in status
            socks.append(s)
        threads = [threading.Thread(target=send_message_of, args=(s, size)) for s in socks]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        codes = [close_code_of(s) for s in socks]
        peak = proc_mem_kib(pid)["VmHWM"]
        for s in socks:
            s.close()
        time.sleep(0.5)
        after = proc_mem_kib(pid)["VmRSS"]
        # 8 x 32 MB offered: the server closed each after the frame header (1009; a close
        # frame can be lost to the reset our unread bytes cause) and held none of it.
        assert 1009 in codes and set(codes) <= {1009, None}, codes
        assert peak - base["VmHWM"] < 48 * 1024, f"peak RSS grew by {(peak - base['VmHWM']) // 1024} MiB"
        assert after - base["VmRSS"] < 48 * 1024
        # a small control message is fine, and the server still answers
        s, _ = raw_handshake(srv.port, "/ws/clip")
        send_message_of(s, 100)
        s.close()
        from .server_fixtures import http_json

        assert http_json(srv.http + "/healthz")[0] == 200
    finally:
        srv.kill()


def test_connection_cap_answers_503(server, tmp_path):
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    srv = server(recordings=[rec], max_connections=3)
    viewers = [open_viewer(f"{srv.ws}/ws/clip") for _ in range(3)]
    try:
        assert srv.get("/healthz")[0] == 503
    finally:
        for v in viewers:
            v.close()
    wait_for(lambda: srv.get("/healthz")[0] == 200, what="capacity back")


# ---- 8: DNS rebinding -------------------------------------------------------------------------
def test_host_header_must_name_this_server(server, tmp_path):
    from .server_fixtures import http_json
    import urllib.request

    rec = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    srv = server(recordings=[rec], ingest_token=None, insecure_local_ingest=True, public_names=["tele.example"])

    def get(host):
        req = urllib.request.Request(srv.http + "/healthz", headers={"Host": host})
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        try:
            return opener.open(req, timeout=5).status
        except urllib.error.HTTPError as e:
            return e.code

    assert get("evil.example") == 421
    assert get(f"evil.example:{srv.port}") == 421
    for ok in (f"127.0.0.1:{srv.port}", "localhost", f"[::1]:{srv.port}", "tele.example", "10.1.2.3:8360"):
        assert get(ok) == 200, ok
    # the rebinding page: Host and Origin both name the attacker's domain
    evil = f"evil.example:{srv.port}"
    for path in ("/ws/clip", "/ingest/pushed"):
        s, status = raw_handshake(srv.port, path, host=evil, origin=f"http://{evil}")
        s.close()
        assert b" 101 " not in status and b"403" in status, (path, status)
    s, status = raw_handshake(srv.port, "/ws/clip")
    s.close()
    assert b" 101 " in status
    assert http_json(srv.http + "/healthz")[0] == 200


# ---- 9 at ingest: pathological headers are refused records, not dropped connections -----------
def test_ingest_refuses_pathological_headers_and_keeps_the_producer(server):
    from viewer_py.format.records import KIND_HEADER, envelope

    srv = server()
    p = open_producer(f"{srv.ws}/ingest/live")
    base = {"format": "tele360", "codec": "hevc", "views": 2, "tile_width": 64, "tile_height": 64, "fps": 30}
    bad = [
        json.dumps(base).encode()[:-1] + b', "extra": {"a": ' + b"[" * 3000 + b"]" * 3000 + b"}}",
        json.dumps(base).encode()[:-1] + b', "extra": {"n": ' + b"7" * 5000 + b"}}",
        json.dumps({**base, "extra": [1, 2, 3]}).encode(),
        json.dumps({**base, "gop": 2 ** 64}).encode(),
        json.dumps({**base, "fps": 1e-300}).encode(),
        json.dumps({**base, "format_version": "1"}).encode(),
    ]
    for payload in bad:
        p.send(envelope(KIND_HEADER, payload))
        err = json.loads(p.recv(timeout=5))
        assert err["kind"] == "MalformedRecord", err
    header, recs = tiny_sequence()
    p.send(header.to_bytes())  # the connection is still there and works
    wait_for(lambda: srv.app.state.hub.get("live") is not None, what="stream")
    p.close()


# ---- 13: a frozen producer loses its stream name after the idle timeout ------------------------
def test_frozen_producer_is_disconnected_after_idle_timeout(server):
    srv = server(ingest_idle_timeout_s=0.5)
    header, recs = tiny_sequence()
    p = open_producer(f"{srv.ws}/ingest/live")
    p.send(header.to_bytes())
    p.send(recs[0])
    t0 = time.monotonic()
    code, reason = close_of(p, timeout=5)
    assert code == 4408 and "no record" in reason
    assert time.monotonic() - t0 < 3
    p2 = open_producer(f"{srv.ws}/ingest/live")  # the name is free again
    p2.send(header.to_bytes())
    p2.send(recs[0])
    wait_for(lambda: srv.app.state.producers.get("live"), what="second producer")
    p2.close()


# ---- 7: bounded GOP cache, memory freed when the producer leaves, idle streams expire ----------
def test_gop_cache_is_bounded_and_freed(server):
    from .server_fixtures import fake_frame, fake_header

    srv = server(gop_cache_frames=50, gop_cache_bytes=600_000, stream_expire_s=1.0)
    p = open_producer(f"{srv.ws}/ingest/live")
    p.send(fake_header(gop=1000).to_bytes())
    for i in range(200):  # one keyframe, then 199 P-frames of ~20 KB
        p.send(fake_frame(i, gop=1000, au_bytes=10_000))
    wait_for(lambda: srv.get("/api/streams/live/stats")[1].get("frames_in") == 200, what="frames in")
    st = srv.get("/api/streams/live/stats")[1]
    assert st["gop_cached"] <= 50 and st["gop_bytes"] <= 600_000 and st["gop_overflows"] >= 1
    # a late joiner gets the header, then waits for the next keyframe (no broken GOP)
    late = open_viewer(f"{srv.ws}/ws/live")
    assert kind(late.recv(timeout=5)) == "H"
    assert recv_until_quiet(late, 0.4) == []
    p.send(fake_frame(1000, gop=1000, au_bytes=10_000))  # a keyframe
    got = recv_n(late, 1)
    assert frame_index(got[0]) == 1000
    # bytes: 30 frames of ~20 KB exceed 600 KB before 50 frames
    for i in range(1001, 1040):
        p.send(fake_frame(i, gop=1000, au_bytes=10_000))
    wait_for(lambda: srv.get("/api/streams/live/stats")[1].get("frames_in") == 240, what="frames in")
    st = srv.get("/api/streams/live/stats")[1]
    assert st["gop_bytes"] <= 600_000 and st["gop_cached"] < 31
    # the producer leaves: the cache is freed at once, the stream expires after 1 s
    p.close()
    wait_for(lambda: srv.get("/api/streams/live/stats")[1].get("producer_connected") is False, what="producer gone")
    assert srv.get("/api/streams/live/stats")[1]["gop_cached"] == 0
    code, _ = close_of(late, timeout=10)
    assert code == 1001
    assert srv.get("/api/streams/live")[0] == 404


# ---- 12: clear 4xx answers ---------------------------------------------------------------------
def test_symlinked_recording_is_a_4xx(server, tmp_path):
    real = write_tiny_recording(tmp_path / "elsewhere.t360", frames=10, gop=5)
    folder = tmp_path / "recordings"
    folder.mkdir()
    (folder / "linked.t360").symlink_to(real)
    srv = server()
    status, body = srv.post("/api/recordings/linked/open", {})
    assert status == 400 and "symbolic link" in body["detail"]
    assert srv.get("/api/recordings")[1] == []
