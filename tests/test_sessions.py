"""Per-viewer playback sessions as a resource (issue 24; docs/SECURITY.md "Playback sessions"):
real uvicorn servers (in a thread, or ``tele360 serve`` in a subprocess where the process's
memory and log lines are measured), real WebSocket clients connecting from distinct
loopback addresses (127.0.0.2, 127.0.0.3, ...: distinct clients to the server).

- one address cannot take every place: its sessions are capped, refused with 1013 and a
  reason naming the limit, while another address still gets in; its own idle session makes
  room for its next one; behind a proxy the address is X-Forwarded-For's, from trusted
  proxies only;
- sessions leave ``shared_reserve`` places to viewers of the shared playback (WebSocket and
  WebRTC signaling);
- a burst of sessions opened and dropped leaves cursors that read nothing while they
  linger, and the shared viewer keeps its rate; their memory is returned once they expire;
- session ids never reach the log; ``/view`` is ``no-store`` with a Content-Security-Policy
  the page works under, and its ``?offer=`` cannot send the offer to another origin.
"""
from __future__ import annotations

import asyncio
import json
import re
import socket
import time
import urllib.request
from urllib.parse import urlsplit

import pytest
from websockets.sync.client import connect

from tests.support.servers import (
    Collector, ServerProcess, close_of, fake_frame, fake_header, http_json, kind, proc_mem_kib,
    write_tiny_recording,
)
from tests.support.waiting import wait_for

pytestmark = pytest.mark.timeout(240)


def sid(n: int, tag: str = "s") -> str:
    return f"{tag}{n:021d}"  # 22 characters, like the page's ids


def viewer_from(url: str, address: str = "127.0.0.1", headers: dict | None = None):
    """A WebSocket viewer whose connection comes from ``address`` (any 127.x.y.z is ours)."""
    port = int(url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
    sock = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(address, 0))
    return connect(url, compression=None, max_size=None, proxy=None, sock=sock, open_timeout=10, close_timeout=1,
                   additional_headers=headers).__enter__()  # (closed by the tests)


def first_frame(ws, timeout: float = 15.0) -> bool:
    """Read up to the first frame record; False when the server closed first."""
    from websockets.exceptions import ConnectionClosed

    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if kind(ws.recv(timeout=max(0.01, deadline - time.monotonic()))) == "F":
                return True
    except ConnectionClosed:
        return False
    raise AssertionError("no frame and no close within the timeout")


def write_fake_recording(path, frames: int = 60, gop: int = 30, au_bytes: int = 40_000):
    """Well-formed records of ~2 x ``au_bytes`` (the server never decodes): a recording whose
    records weigh what the demo's do, without encoding anything."""
    from viewer_py.format.recording import RecordingWriter

    with RecordingWriter(path, fake_header(gop=gop)) as w:
        for i in range(frames):
            w.append(fake_frame(i, gop=gop, au_bytes=au_bytes))
    return path


def registry(srv, stream="clip"):
    return srv.app.state.server.sources[stream].player.sessions


# ---- per-client limit --------------------------------------------------------------------------
def test_one_address_cannot_take_every_session_place(server, tmp_path):
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    srv = server(recordings=[rec], max_sessions_per_client=2)
    mine = [viewer_from(f"{srv.ws}/ws/clip?session={sid(i)}", "127.0.0.2") for i in range(2)]
    assert all(first_frame(v) for v in mine)
    third = viewer_from(f"{srv.ws}/ws/clip?session={sid(2)}", "127.0.0.2")
    code, reason = close_of(third)
    assert code == 1013, (code, reason)
    assert "too many playback sessions from 127.0.0.2" in reason and "--max-sessions-per-client" in reason
    # another address gets in meanwhile
    other = viewer_from(f"{srv.ws}/ws/clip?session={sid(0, 'o')}", "127.0.0.3")
    assert first_frame(other)
    # the first address leaves one: its lingering session makes room for its next one
    mine[0].close()
    reg = registry(srv)
    wait_for(lambda: reg.get(sid(0)) is not None and reg.get(sid(0)).attached == 0, what="the session idle")
    again = viewer_from(f"{srv.ws}/ws/clip?session={sid(3)}", "127.0.0.2")
    assert first_frame(again)
    assert reg.get(sid(0)) is None and reg.evicted == 1  # (its own idle session, not 127.0.0.3's)
    assert sorted(s.client for s in reg.sessions.values()) == ["127.0.0.2", "127.0.0.2", "127.0.0.3"]
    # a WebRTC offer of a new session from an address at its limit: 429 at signaling
    from tests.support.offers import make_offer, run_async

    local = [viewer_from(f"{srv.ws}/ws/clip?session={sid(i, 'l')}", "127.0.0.1") for i in range(2)]
    assert all(first_frame(v) for v in local)

    async def offer():
        pc, sdp = await make_offer()
        try:
            return srv.post(f"/offer?session={sid(9, 'l')}", {"sdp": sdp, "type": "offer", "stream": "clip"})
        finally:
            await pc.close()

    status, body = run_async(offer())
    assert status == 429 and "too many playback sessions from 127.0.0.1" in body["detail"], (status, body)
    for v in mine[1:] + [other, again, *local]:
        v.close()


def test_behind_a_proxy_the_address_comes_from_trusted_forwarded_headers(server, tmp_path):
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    # the proxy (us, 127.0.0.1) is trusted: X-Forwarded-For names the client
    srv = server(recordings=[rec], max_sessions_per_client=1, forwarded_allow_ips="127.0.0.1")
    a = viewer_from(f"{srv.ws}/ws/clip?session={sid(1)}", headers={"X-Forwarded-For": "198.51.100.7"})
    b = viewer_from(f"{srv.ws}/ws/clip?session={sid(2)}", headers={"X-Forwarded-For": "198.51.100.8"})
    assert first_frame(a) and first_frame(b)
    c = viewer_from(f"{srv.ws}/ws/clip?session={sid(3)}", headers={"X-Forwarded-For": "198.51.100.7"})
    code, reason = close_of(c)
    assert code == 1013 and "198.51.100.7" in reason, (code, reason)
    # a server that does not trust this proxy counts the proxy's own address
    srv2 = server(recordings=[rec], max_sessions_per_client=1, forwarded_allow_ips="192.0.2.1")
    d = viewer_from(f"{srv2.ws}/ws/clip?session={sid(1)}", headers={"X-Forwarded-For": "198.51.100.7"})
    assert first_frame(d)
    e = viewer_from(f"{srv2.ws}/ws/clip?session={sid(2)}", headers={"X-Forwarded-For": "198.51.100.8"})
    code, reason = close_of(e)
    assert code == 1013 and "from 127.0.0.1" in reason, (code, reason)
    for v in (a, b, d):
        v.close()


# ---- places kept for the shared playback --------------------------------------------------------
def test_sessions_leave_places_for_viewers_of_the_shared_playback(server, tmp_path):
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    srv = server(recordings=[rec], max_viewers_per_stream=4, shared_reserve=2)
    held = [viewer_from(f"{srv.ws}/ws/clip?session={sid(i)}", f"127.0.0.{2 + i}") for i in range(2)]
    assert all(first_frame(v) for v in held)
    late = viewer_from(f"{srv.ws}/ws/clip?session={sid(5)}", "127.0.0.9")
    code, reason = close_of(late)
    assert code == 1013 and "playback sessions full" in reason and "2 kept for the shared playback" in reason
    # the WebRTC signaling of a session says so too (503), before any peer connection
    from tests.support.offers import make_offer, run_async

    async def offer(query):
        pc, sdp = await make_offer()
        try:
            return srv.post(f"/offer{query}", {"sdp": sdp, "type": "offer", "stream": "clip"})
        finally:
            await pc.close()

    status, body = run_async(offer(f"?session={sid(6)}"))
    assert status == 503 and "playback sessions full" in body["detail"], (status, body)
    # viewers of the shared playback still get both kept places
    shared = [viewer_from(f"{srv.ws}/ws/clip", f"127.0.0.{20 + i}") for i in range(2)]
    assert all(first_frame(v) for v in shared)
    assert srv.get("/api/streams/clip")[1]["viewers"] == 4
    # and then the stream is full for everyone
    fifth = viewer_from(f"{srv.ws}/ws/clip", "127.0.0.30")
    code, reason = close_of(fifth)
    assert code == 1013 and "maximum of 4 viewers" in reason, (code, reason)
    for v in held + shared:
        v.close()


def test_shared_reserve_must_leave_places_for_sessions():
    from server.config import ConfigError, ServerConfig

    assert ServerConfig(max_viewers_per_stream=64).session_places == 48  # a quarter kept by default
    assert ServerConfig(max_viewers_per_stream=64, shared_reserve=0).session_places == 64
    with pytest.raises(ConfigError, match="reserved places"):
        ServerConfig(max_viewers_per_stream=8, shared_reserve=8, demo=False).validate()


# ---- what a burst of sessions costs -------------------------------------------------------------
def burst(ws_base: str, n: int, per_address: int = 8, stream: str = "clip", hold_s: float = 0.0) -> list[str]:
    """``n`` fresh sessions opened at once from 127.0.0.2, .3, ... (``per_address`` each):
    each reads its first frame, keeps reading ``hold_s``, and leaves. Their outcomes."""
    import websockets

    async def one(k: int) -> str:
        url = f"{ws_base}/ws/{stream}?session={sid(k, f'b{time.monotonic_ns() % 10**6}x')}"
        try:
            async with websockets.connect(url, compression=None, max_size=None, proxy=None, max_queue=4,
                                          local_addr=(f"127.0.0.{2 + k // per_address}", 0), open_timeout=20) as ws:
                while (await asyncio.wait_for(ws.recv(), 20))[4] != 0x46:
                    pass
                end = time.monotonic() + hold_s
                while time.monotonic() < end:
                    await asyncio.wait_for(ws.recv(), 5)
            return "ok"
        except websockets.ConnectionClosed as e:
            return f"closed {e.rcvd.code if e.rcvd else None} {e.rcvd.reason if e.rcvd else ''}"

    async def all_of():
        return await asyncio.gather(*(one(k) for k in range(n)))

    return asyncio.run(all_of())


@pytest.mark.serial  # the shared viewer's rate, which a second test worker would slow (scripts/test.sh)
def test_a_burst_of_idle_sessions_costs_nothing_and_the_shared_viewer_keeps_its_rate(server, tmp_path):
    rec = write_fake_recording(tmp_path / "clip.t360", frames=60, gop=30, au_bytes=40_000)
    srv = server(recordings=[rec], session_linger_s=120.0)  # they linger all through the test
    shared = Collector(viewer_from(f"{srv.ws}/ws/clip", "127.0.0.200"))
    shared.start()
    wait_for(lambda: len(shared.frames()) >= 40, timeout=20, what="the shared viewer playing")
    player = srv.app.state.server.sources["clip"].player
    t0, n0, p0 = time.monotonic(), len(shared.frames()), player.published
    outcomes = burst(srv.ws, 48)
    assert outcomes.count("ok") == 48, sorted(set(outcomes))
    reg = player.sessions
    wait_for(lambda: len(reg.sessions) == 48 and reg.viewer_count() == 0, timeout=20, what="48 idle sessions")
    # (a read already under way when the viewer left completes, and a read that was waiting for
    # the lock then; after that each cursor's task parks, waiting for a viewer)
    wait_for(lambda: all(s.player.parked for s in reg.sessions.values()), timeout=10,
             what="every idle cursor parked")
    # lingering cursors read nothing: their position stands still and their streams hold no records
    before = {s.id: (s.player.published, s.player.pos) for s in reg.sessions.values()}
    time.sleep(1.5)  # (a window to watch them in: nothing is awaited)
    assert {s.id: (s.player.published, s.player.pos) for s in reg.sessions.values()} == before
    assert all(not r.gop and not r.viewers for s in reg.sessions.values() for r in s.stream.renditions)
    wait_for(lambda: time.monotonic() - t0 >= 6.0, timeout=30, what="six seconds")
    secs = time.monotonic() - t0
    got, published = len(shared.frames()) - n0, player.published - p0
    # 30 fps; generous margins (a loaded 2-core machine): benchmarks/bench_sessions.py has the numbers
    assert published >= 0.85 * 30 * secs, (published, secs)
    assert got >= 0.85 * 30 * secs, (got, secs)
    assert shared.closed is None
    shared.stop()


def test_a_viewer_joining_a_cursor_gets_its_frame_at_once(server, tmp_path):
    """A cursor's streams cache no GOP: a joiner (a reconnecting page, a second tab) gets the
    GOP up to the cursor's frame read again, even while the cursor is paused; and a
    server-decoded viewer of a session decodes from it too."""
    from tests.support.servers import frame_index, recv_n

    rec = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    srv = server(recordings=[rec])
    a = viewer_from(f"{srv.ws}/ws/clip?session={sid(1)}")
    assert first_frame(a)
    ctl = f"/api/streams/clip/sessions/{sid(1)}/control"
    assert srv.post(ctl, {"action": "pause"})[0] == 200
    st = srv.post(ctl, {"action": "seek", "frame": 13})[1]
    assert st["state"] == "paused" and st["frame_index"] == 13
    reg = registry(srv)
    assert all(not r.gop for r in reg.get(sid(1)).stream.renditions)  # nothing cached
    a.close()
    wait_for(lambda: reg.get(sid(1)).attached == 0, what="the session idle")
    b = viewer_from(f"{srv.ws}/ws/clip?session={sid(1)}")  # the page again, same session
    got = recv_n(b, 5)
    assert kind(got[0]) == "H" and [frame_index(m) for m in got[1:]] == [10, 11, 12, 13]
    # a server-decoded viewer of another session: its decoder gets the cursor's records
    d = viewer_from(f"{srv.ws}/ws/clip?decoded=1&session={sid(2)}")
    msgs = recv_n(d, 3, timeout=60)
    assert kind(msgs[0]) == "H" and all(kind(m) == "D" for m in msgs[1:])
    for v in (b, d):
        v.close()


def test_memory_is_returned_once_a_burst_of_sessions_expired(tmp_path):
    rec = write_fake_recording(tmp_path / "clip.t360", frames=60, gop=30, au_bytes=60_000)
    srv = ServerProcess("--no-demo", "--data-dir", str(tmp_path), "--recording", str(rec), "--session-linger", "1",
                        "--max-viewers", "64", "--no-progress")
    try:
        pid = srv.proc.pid

        def sessions() -> int:
            return http_json(srv.http + "/api/streams/clip")[1]["playback_sessions"]

        assert burst(srv.ws, 4, hold_s=0.5).count("ok") == 4  # (warm-up: imports, first allocations)
        wait_for(lambda: sessions() == 0, timeout=20, what="the warm-up sessions expired")
        start = proc_mem_kib(pid)["VmRSS"] / 1024
        for round_ in range(3):
            outcomes = burst(srv.ws, 48, hold_s=1.5)  # watched a while: records in flight per session
            assert outcomes.count("ok") == 48, sorted(set(outcomes))
            wait_for(lambda: sessions() == 0, timeout=30, what="the sessions expired")
            wait_for(lambda: proc_mem_kib(pid)["VmRSS"] / 1024 < start + 50, timeout=10,
                     what=f"RSS back within 50 MiB of {start:.0f} MiB after burst {round_ + 1} "
                          f"(now {proc_mem_kib(pid)['VmRSS'] / 1024:.0f} MiB, peak {proc_mem_kib(pid)['VmHWM'] / 1024:.0f})")
    finally:
        srv.kill()


# ---- session ids are credentials: never logged, never cached ------------------------------------
def test_session_ids_never_reach_the_log(tmp_path):
    import signal

    rec = write_tiny_recording(tmp_path / "clip.t360", frames=40, gop=10)
    srv = ServerProcess("--no-demo", "--data-dir", str(tmp_path), "--recording", str(rec), "--no-progress")
    ids = [sid(1, "Q"), sid(2, "Q"), sid(3, "Q")]
    try:
        v = viewer_from(f"{srv.ws}/ws/clip?codec=hevc&session={ids[0]}")
        assert first_frame(v)
        ctl = f"{srv.http}/api/streams/clip/sessions/{ids[0]}/control"
        assert http_json(ctl)[0] == 200
        assert http_json(ctl, {"action": "pause"})[0] == 200
        assert http_json(f"{srv.http}/api/streams/clip/sessions/{ids[1]}/control")[0] == 404
        assert http_json(f"{srv.http}/offer?session={ids[2]}", {"sdp": "v=0", "type": "offer", "stream": "clip"})[0] == 400
        v.close()
        wait_for(lambda: any("viewer left" in line for line in srv.lines), what="the viewer's last line")
    finally:
        srv.kill(signal.SIGTERM)
    text = "".join(srv.lines)
    for s in ids:
        assert s not in text and s[4:12] not in text, [line for line in srv.lines if s[4:12] in line]
    # the lines are there, with the ids cut to 4 characters
    assert "/ws/clip?codec=hevc&session=Q000…" in text, text[-3000:]
    assert "/sessions/Q000…/control" in text and "/offer?session=Q000…" in text


def view_page(srv, path: str = "/view/clip", host: str | None = None):
    req = urllib.request.Request(srv.http + path, headers={"Host": host} if host else {})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(req, timeout=10) as r:
            return r.status, r.headers, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read().decode()


def test_view_page_is_not_stored_and_has_a_content_security_policy(server, tmp_path):
    rec = write_tiny_recording(tmp_path / "clip.t360", frames=20, gop=10)
    srv = server(recordings=[rec], public_names=["*"])
    status, headers, html = view_page(srv)
    assert status == 200 and headers["Cache-Control"] == "no-store"
    csp = dict(d.strip().split(" ", 1) for d in headers["Content-Security-Policy"].split(";"))
    assert csp["default-src"] == "'none'" and csp["script-src"] == "'self'" and csp["worker-src"] == "'self'"
    assert f"ws://127.0.0.1:{srv.port}" in csp["connect-src"].split() and "'self'" in csp["connect-src"].split()
    nonce = re.search(r"'nonce-([^']+)'", csp["style-src"]).group(1)
    assert f'<style nonce="{nonce}">' in html
    # the only inline script is the JSON config, which no policy executes
    scripts = re.findall(r"<script([^>]*)>", html)
    assert all('type="application/json"' in s or "src=" in s for s in scripts), scripts
    assert view_page(srv)[1]["Content-Security-Policy"] != headers["Content-Security-Policy"]  # a nonce per page
    # unknown stream (404) and invalid name (400): not stored either
    assert view_page(srv, "/view/nope")[1]["Cache-Control"] == "no-store"
    status, headers, _ = view_page(srv, "/view/bad.name")
    assert status == 400 and headers["Cache-Control"] == "no-store"
    # a Host that would extend the policy never goes into it
    _, headers, _ = view_page(srv, host="evil.example; script-src *")
    assert "evil" not in headers["Content-Security-Policy"]


@pytest.mark.browser
def test_viewer_plays_under_its_policy_and_offer_stays_on_its_origin(tmp_path):
    """Headless Chromium: the page plays with its Content-Security-Policy and reports no
    violation; ``?offer=`` of another origin is ignored with a notice and nothing is sent
    there (the same-origin path is still used)."""
    from tests.support.browser import DEFAULT_TIMEOUT_MS, require_chromium
    from tests.support.servers import ServerThread, make_config

    chromium = require_chromium()
    from playwright.sync_api import sync_playwright

    from tests.support.browser import CHROMIUM_FLAGS
    from tests.support.records import GOLDEN

    srv = ServerThread(make_config(tmp_path, recordings=[GOLDEN / "tiny_vp9.t360"])).start()
    watch = """window.__csp = []; document.addEventListener('securitypolicyviolation',
        (e) => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));"""
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=chromium, args=CHROMIUM_FLAGS)
            page = b.new_page(viewport={"width": 240, "height": 180})
            page.set_default_timeout(DEFAULT_TIMEOUT_MS)
            page.add_init_script(watch)
            requests = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(f"{srv.http}/view/tiny_vp9")
            page.wait_for_function("() => window.tele360?.state?.framesShown >= 2", timeout=120_000)
            assert page.evaluate("window.__csp") == []
            assert any("/static/web/decode/decoder_worker.js" in u for u in requests) or \
                page.evaluate("window.tele360.state.decodeIn") != "worker"
            # ?offer= naming another origin: refused, with a notice; the WebRTC offer goes to /offer
            with page.expect_request(lambda r: r.url.startswith(f"{srv.http}/offer"), timeout=60_000) as posted:
                page.goto(f"{srv.http}/view/tiny_vp9?transport=webrtc&offer=https://evil.example/offer")
            assert posted.value.method == "POST"
            page.wait_for_function("() => window.tele360?.state?.notices?.some((n) => n.kind === 'offer')", timeout=60_000)
            note = page.evaluate("window.tele360.state.notices.find((n) => n.kind === 'offer').text")
            assert "evil.example" in note and "only to this page's server" in note
            assert not [u for u in requests if urlsplit(u).hostname == "evil.example"]
            assert page.evaluate("window.__csp") == []
            b.close()
    finally:
        srv.stop()


def test_offer_parameter_accepts_same_origin_only():
    """web/app/config.js sameOriginUrl, run in Node (the page's own code)."""
    import shutil
    import subprocess

    from tests.support.servers import ROOT

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    script = """
      const { pathToFileURL } = await import("node:url");
      const { sameOriginUrl } = await import(pathToFileURL(process.argv[1]).href);
      const base = "http://127.0.0.1:8360/view/demo";
      const out = {};
      for (const v of ["/offer?session=x", "http://127.0.0.1:8360/offer", "https://evil.example/offer",
                       "//evil.example/offer", "http://127.0.0.1:9999/offer", "javascript:alert(1)"]) {
        out[v] = sameOriginUrl(v, base);
      }
      console.log(JSON.stringify(out));
    """
    res = subprocess.run([node, "--input-type=module", "-e", script, str(ROOT / "web/app/config.js")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["/offer?session=x"] == {"url": "/offer?session=x", "error": None}
    assert out["http://127.0.0.1:8360/offer"]["url"] == "/offer"
    for bad in ("https://evil.example/offer", "//evil.example/offer", "http://127.0.0.1:9999/offer",
                "javascript:alert(1)"):
        assert out[bad]["url"] is None and "only to this page's server (http://127.0.0.1:8360)" in out[bad]["error"]
