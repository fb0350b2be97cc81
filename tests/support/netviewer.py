"""A Tele360 viewer behind a shaped link, and the figures of what it got (docs/NETWORK.md
"Measured"; benchmarks/bench_network.py and tests/test_network.py use it).

Run it inside a ShapedLink's client namespace (tests/support/netlab.py ``run_in_client``):

    python -m tests.support.netviewer ws://SERVER:PORT/ws/STREAM --seconds 60           # receive only
    python -m tests.support.netviewer ws://SERVER:PORT/ws/STREAM --seconds 60 --decode  # the real viewer
    python -m tests.support.netviewer ws://SERVER:PORT/ws/STREAM --seconds 60 --webrtc --hosts CLIENT_ADDR

- **receive only**: a WebSocket that reads every record and decodes nothing (cheap: many of
  them fit on one machine). It sends no viewer report, so the server's rung choice sees only
  the link. A frame "arrives" when its record is received.
- ``--decode``: the SDK's live viewer (viewer_py/transport/live.py): it decodes every frame
  (PyAV) into Gaussians and sends the viewer report every second, as the browser does (the
  server steps a viewer that decodes under 80 % of the frame rate down a rung). A frame
  "arrives" when it came out of the decoder.
- ``--webrtc``: receive only, as the first, but over the server's WebRTC data channel
  (viewer_py/transport/webrtc_client.py, aiortc; ``POST /offer`` to the URL's server, for its
  stream and ``?rung=``). ICE gathers on ``--hosts`` only (start_viewer gives the link's
  client address); the server must gather on its ``server_addr``. A frame "arrives" when its
  record is whole.

It prints one JSON object (at the end, or at SIGTERM): ``frames``, one ``[arrival, capture, frame_index, rung, bytes,
keyframe]`` per frame in arrival order (wall-clock seconds, ``time.time()``: the namespaces
share the machine's clock, and the server re-stamps recordings' capture timestamps to its
send time, so arrival - capture is the glass-to-glass latency), and ``started`` / ``ended``.
:func:`figures` turns that into what the issue's goals are stated in.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from viewer_py.transport.live_stats import percentile  # (the clients' own definition)

STALL_S = 0.3  # a gap between frames over this is a stall (issue 20)
WARMUP_S = 2.0  # frame rate and latency are counted after the first frames' start-up


# ---- the clients -----------------------------------------------------------------------------
STOP = threading.Event()  # set by SIGTERM: end the run and print what there is
POLL_S = 0.25  # how often a waiting client looks at STOP


def receive(url: str, seconds: float, timeout: float = 15.0) -> dict:
    """Every record of ``url`` for ``seconds`` (or until STOP); no decoding, no reports."""
    from websockets.sync.client import connect

    from viewer_py.format.records import parse_record, peek

    frames: list[list] = []
    rung = None
    started = time.time()
    end = time.monotonic() + seconds
    last = time.monotonic()
    with connect(url, open_timeout=timeout, proxy=None, max_size=None, compression=None) as ws:
        while (left := end - time.monotonic()) > 0 and not STOP.is_set():
            try:
                data = ws.recv(timeout=min(left, POLL_S))
            except TimeoutError:
                if time.monotonic() - last > timeout:
                    raise TimeoutError(f"{url}: no record for {timeout:g} s") from None
                continue
            now = time.time()
            last = time.monotonic()
            if isinstance(data, str):
                continue
            meta = peek(data)
            if meta.is_header:
                rung = (parse_record(data)[0].extra or {}).get("rung")
                continue
            frames.append([now, meta.timestamp, meta.frame_index, rung, len(data), meta.keyframe])
    return {"mode": "receive", "started": started, "ended": time.time(), "frames": frames}


def receive_webrtc(base_url: str, stream: str, seconds: float, timeout: float = 15.0, *,
                   hosts: str | None = None, rung: int | None = None) -> dict:
    """As :func:`receive`, over the WebRTC data channel of the server at ``base_url``
    (``http://HOST:PORT``) for ``stream``: every whole record for ``seconds`` (or until STOP),
    no decoding, no reports. ``hosts``: where ICE gathers (viewer_py/transport/ice_policy.py);
    ``rung``: pin a rung (``?rung=``). A TimeoutError after ``timeout`` s without a record (the
    connection's own, naming the ICE state, if the data channel does not open)."""
    return asyncio.run(_receive_webrtc(base_url, stream, seconds, timeout, hosts, rung))


async def _receive_webrtc(base_url: str, stream: str, seconds: float, timeout: float, hosts, rung) -> dict:
    from viewer_py.format.records import parse_record, peek
    from viewer_py.transport.webrtc_client import webrtc_records
    from viewer_py.transport.ws_client import ClientStats

    frames: list[list] = []
    stats = ClientStats()
    state = {"rung": None, "last": time.monotonic(), "records": 0}

    async def consume() -> None:
        async for data in webrtc_records(base_url, stream, timeout=timeout, hosts=hosts, rung=rung, stats=stats):
            now = time.time()
            state["last"] = time.monotonic()
            state["records"] += 1
            meta = peek(data)
            if meta.is_header:
                state["rung"] = (parse_record(data)[0].extra or {}).get("rung")
                continue
            frames.append([now, meta.timestamp, meta.frame_index, state["rung"], len(data), meta.keyframe])

    started = time.time()
    end = time.monotonic() + seconds
    task = asyncio.create_task(consume())
    try:
        while (left := end - time.monotonic()) > 0 and not STOP.is_set():
            await asyncio.wait({task}, timeout=min(left, POLL_S))
            if task.done():
                task.result()  # (the connection's error, if it failed)
                break  # (the server ended the connection)
            # before the first record the connection's own timeout (with the ICE state) comes first
            grace = timeout + (0 if state["records"] else 5.0)
            if time.monotonic() - state["last"] > grace:
                raise TimeoutError(f"{base_url} ({stream}, WebRTC): no record for {grace:g} s")
    finally:
        if not task.done():
            task.cancel()  # (the records' iterator closes the peer connection)
            await asyncio.wait({task}, timeout=5)
        with contextlib.suppress(asyncio.CancelledError):
            if task.done() and not task.cancelled():
                task.exception()  # (retrieved: no "never retrieved" warning after an error above)
    return {"mode": "receive-webrtc", "started": started, "ended": time.time(), "frames": frames,
            "client_dropped": stats.dropped}


def webrtc_target(url: str) -> tuple[str, str, int | None]:
    """``ws://HOST:PORT/ws/STREAM[?rung=N]`` (a WebSocket viewer's URL) -> the WebRTC
    viewer's (``http://HOST:PORT``, STREAM, the pinned rung or None)."""
    u = urlsplit(url)
    parts = [x for x in u.path.split("/") if x]
    if len(parts) != 2 or parts[0] != "ws":
        raise ValueError(f"not a viewer URL ws://HOST:PORT/ws/STREAM: {url!r}")
    scheme = "https" if u.scheme in ("wss", "https") else "http"
    rung = parse_qs(u.query).get("rung", [None])[0]
    return f"{scheme}://{u.netloc}", parts[1], None if rung in (None, "") else int(rung)


def decode(url: str, seconds: float, timeout: float = 15.0) -> dict:
    """The live viewer's decoded frames of ``url`` for ``seconds`` (or until STOP; reports
    sent as usual)."""
    from viewer_py.transport.live import open_live

    frames: list[list] = []
    started = time.time()
    end = time.monotonic() + seconds
    last = time.monotonic()
    last_bytes = 0
    with open_live(url, timeout=timeout) as live:
        while (left := end - time.monotonic()) > 0 and not STOP.is_set():
            try:
                f = live.next_frame(min(left, POLL_S))
            except TimeoutError:
                if time.monotonic() - last > timeout:
                    raise TimeoutError(f"{url}: no frame for {timeout:g} s") from None
                continue
            last = time.monotonic()
            # (bytes: what arrived since the previous frame came out, records of every kind)
            nbytes, last_bytes = live.stats.bytes - last_bytes, live.stats.bytes
            frames.append([f.live.decoded_at, f.live.capture_time, f.frame_index, f.rung, nbytes, f.record.keyframe])
        reports = live.stats.reports
        dropped = live.stats.dropped
    return {"mode": "decode", "started": started, "ended": time.time(), "frames": frames,
            "reports_sent": reports, "client_dropped": dropped}


# ---- running them behind a link ---------------------------------------------------------------
def start_viewer(link, url: str, seconds: float, *, decode: bool = False, webrtc: bool = False,
                 timeout: float = 15.0):
    """This module as a process in ``link``'s client namespace (a Popen; killed with the link).
    ``webrtc``: the WebRTC receiver of ``url``'s stream, ICE on the link's client address
    (the server's must be its ``server_addr``: server/webrtc.py ``WebRTCManager.hosts``)."""
    if decode and webrtc:
        raise ValueError("a viewer decodes (WebSocket) or receives over WebRTC, not both")
    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, "-m", "tests.support.netviewer", url, "--seconds", str(seconds), "--timeout", str(timeout)]
    env = {**os.environ, "PYTHONPATH": str(root)}
    if decode:
        cmd.append("--decode")
    if webrtc:
        cmd += ["--webrtc", "--hosts", link.client_addr]
        # (the offer is an HTTP POST: no proxy of the environment is reachable from the namespace)
        env = {k: v for k, v in env.items() if k.lower() not in ("http_proxy", "https_proxy", "all_proxy")}
    return link.run_in_client(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root, env=env)


def collect(proc, timeout: float, *, stop: bool = False) -> dict:
    """A viewer process's run (``frames`` ...), or ``{"error": ...}`` saying how it failed;
    ``stop``: end its run now (SIGTERM: it prints what it got)."""
    if stop and proc.poll() is None:
        proc.terminate()
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate(timeout=10)
        return {"error": f"viewer still running after {timeout:g} s", "stderr": err[-2000:]}
    if proc.returncode != 0:
        return {"error": f"viewer exited {proc.returncode}", "stderr": err[-2000:]}
    return json.loads(out)


class StatsPoller:
    """``GET /api/streams/ID/stats`` every ``interval`` s in a thread: what the server saw of
    each viewer (rung, switches and their reasons, queue delay, estimate, bytes sent).
    ``samples``: (time.time(), the stats' ``viewers``)."""

    def __init__(self, http: str, stream: str, interval: float = 0.5):
        self.url = f"{http}/api/streams/{stream}/stats"
        self.interval = interval
        self.samples: list[tuple[float, list]] = []
        self.ingest: list[tuple[float, float]] = []  # (time.time(), the stream's ingest fps): the source keeping up
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="stats-poller")
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def get(self) -> dict:
        with self._opener.open(self.url, timeout=5) as r:
            return json.loads(r.read())

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                st = self.get()
                self.samples.append((time.time(), st["viewers"]))
                self.ingest.append((time.time(), st.get("ingest_fps")))
            except (OSError, ValueError):
                self.errors += 1

    def __enter__(self) -> "StatsPoller":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)

    def last(self) -> list:
        return self.samples[-1][1] if self.samples else []


# ---- the figures -----------------------------------------------------------------------------


def rung_switches(frames) -> list[dict]:
    """Where consecutive frames are of different rungs: {t, from, to, frame_index}."""
    out = []
    for prev, f in zip(frames, frames[1:]):
        if f[3] != prev[3]:
            out.append({"t": f[0], "from": prev[3], "to": f[3], "frame_index": f[2]})
    return out


def figures(run: dict, *, warmup_s: float = WARMUP_S, steady_after_s: float = 3.0, top_rung: int = 0) -> dict:
    """What one viewer got (``run`` as printed by this module), in the issue's terms:

    - ``fps``: frames that arrived per second after the first ``warmup_s`` of frames;
    - ``latency_ms``: glass-to-glass p50 / p95 / max over those frames, and the p50 of the
      last 5 s (a viewer falling behind has it far above the whole run's);
    - ``stalls``: gaps over STALL_S between frames after the first rung switch (after the
      warm-up without one), and the longest gap;
    - ``rung_switches`` (all, and after ``steady_after_s``), the rung at the end, the share
      of time at each rung; ``skipped``: frames the viewer never got (frame index gaps);
    - ``delivered_mbit``: record bytes per second after the warm-up."""
    frames = run["frames"]
    if not frames:
        return {"frames": 0, "fps": 0.0, "error": "no frame arrived"}
    t_first = frames[0][0]
    t_end = run["ended"]
    w0 = t_first + warmup_s
    win = [f for f in frames if f[0] >= w0]
    span = max(1e-6, t_end - w0)
    lat = [(f[0] - f[1]) * 1e3 for f in win]
    tail = [(f[0] - f[1]) * 1e3 for f in win if f[0] >= t_end - 5.0]
    switches = rung_switches(frames)
    after = switches[0]["t"] if switches else w0
    gaps = [b[0] - a[0] for a, b in zip(frames, frames[1:]) if a[0] >= after]
    skipped = sum(b[2] - a[2] - 1 for a, b in zip(frames, frames[1:]) if b[2] > a[2] + 1)
    share: dict = {}
    for a, b in zip(frames, frames[1:]):
        share[a[3]] = share.get(a[3], 0.0) + (b[0] - a[0])
    total = sum(share.values()) or 1.0

    def r(v, k=1):
        return None if v is None else round(v, k)

    return {
        "frames": len(frames), "first_frame_s": r(t_first - run["started"], 2),
        "fps": r(len(win) / span, 2),
        "latency_ms": {"p50": r(percentile(lat, 50)), "p95": r(percentile(lat, 95)), "max": r(max(lat, default=None)),
                       "last_5s_p50": r(percentile(tail, 50))},
        "stalls": sum(1 for g in gaps if g > STALL_S), "max_gap_ms": r(max(gaps, default=0.0) * 1e3),
        "rung_switches": len(switches),
        "rung_switches_after_steady": sum(1 for s in switches if s["t"] - t_first >= steady_after_s),
        "rung_at_end": frames[-1][3], "top_rung_share": r(share.get(top_rung, 0.0) / total, 3),
        "rung_share": {str(k): r(v / total, 3) for k, v in sorted(share.items(), key=lambda kv: (kv[0] is None, kv[0]))},
        "skipped": skipped, "delivered_mbit": r(8 * sum(f[4] for f in win) / span / 1e6, 2),
        "switches": [{**s, "t": r(s["t"] - t_first, 3)} for s in switches][:40],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("url")
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--decode", action="store_true", help="decode every frame (the SDK's live viewer) and send reports")
    p.add_argument("--webrtc", action="store_true",
                   help="receive over WebRTC (the data channel) instead: the URL names the server, stream and ?rung=")
    p.add_argument("--hosts", default=None, help="--webrtc: the addresses ICE gathers on (comma-separated)")
    p.add_argument("--timeout", type=float, default=15.0, help="give up after this long without a record")
    a = p.parse_args(argv)
    if a.decode and a.webrtc:
        p.error("--decode and --webrtc exclude each other")
    signal.signal(signal.SIGTERM, lambda *_: STOP.set())
    if a.webrtc:
        base, stream, rung = webrtc_target(a.url)
        run = receive_webrtc(base, stream, a.seconds, a.timeout, hosts=a.hosts, rung=rung)
    else:
        run = (decode if a.decode else receive)(a.url, a.seconds, a.timeout)
    json.dump(run, sys.stdout, separators=(",", ":"))
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
