"""Shared helpers for server tests: a real uvicorn server on a free loopback port (in a
thread, or in a subprocess for crash tests), real websockets clients, tiny records.
The ``server`` fixture (a ServerThread per test) is in tests/conftest.py."""
from __future__ import annotations

import functools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import uvicorn
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from viewer_py.format.quantize import Ranges
from viewer_py.format.records import FrameRecord, StreamHeader, parse_record

from .waiting import wait_for

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "test-token"


# ---- records ----------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def tiny_sequence(frames: int = 40, gop: int = 10, codec: str = "hevc") -> tuple[StreamHeader, tuple[bytes, ...]]:
    """Real encoded records of the tiny profile (2 views, 64x64): (header, records)."""
    from viewer_py.codec.encoder import StreamEncoder
    from viewer_py.synth.performer import SyntheticPerformer

    perf = SyntheticPerformer("tiny")
    p = perf.profile
    enc = StreamEncoder(p.views, p.width, p.height, p.fps, codec=codec, qp=28, gop=gop, profile="tiny")
    out = []
    for i in range(frames):
        out.extend(enc.encode(perf.frame(i)))
    out.extend(enc.flush())
    return enc.header, tuple(out)


def write_tiny_recording(path: Path, frames: int = 40, gop: int = 10) -> Path:
    from viewer_py.format.recording import RecordingWriter

    header, recs = tiny_sequence(frames, gop)
    with RecordingWriter(path, header) as w:
        for r in recs:
            w.append(r)
    return path


def write_ladder_recording(path: Path, codec: str = "vp9", frames: int = 40, gop: int = 5, fps: float = 5.0,
                           qps: tuple[int, ...] = (24, 32, 44)) -> Path:
    """A real ladder recording (docs/FORMAT.md 5.3) of the tiny profile: one rung per LSB QP
    in ``qps``, best first. A low frame rate by default: a headless viewer on a busy machine
    still shows every frame, so the server's rung controller (which steps down a viewer that
    shows under 80 % of the frame rate) lets it climb to rung 0."""
    from viewer_py.codec.sequence import encode_sequence
    from viewer_py.synth.performer import SyntheticPerformer

    perf = SyntheticPerformer("tiny")
    encode_sequence((perf.frame(i) for i in range(frames)), path, rungs=list(qps), codec=codec, gop=gop, fps=fps,
                    profile="tiny", progress=False)
    return path


def fake_header(views: int = 2, size: int = 64, gop: int = 10, **kw) -> StreamHeader:
    return StreamHeader(codec="hevc", views=views, tile_width=size, tile_height=size, fps=30.0, gop=gop,
                        profile="fake", **kw)


def fake_frame(index: int, gop: int = 10, views: int = 2, au_bytes: int = 1000, seed: int = 0) -> bytes:
    """A well-formed frame record with random access units (the server never decodes)."""
    rng = np.random.default_rng(seed * 100003 + index)
    r = Ranges(np.array([-1, 0, -1], np.float32), np.array([1, 2, 1], np.float32), -8.0, -2.0)
    cams = np.zeros((views, 9), np.float32)
    cams[:, 0] = 1.0
    cams[:, 7:] = 0.7
    return FrameRecord(index, time.time(), index % gop == 0, r, cams,
                       rng.bytes(au_bytes), rng.bytes(au_bytes)).to_bytes()


def frame_index(data: bytes) -> int:
    return int.from_bytes(data[16:20], "little")


def is_key(data: bytes) -> bool:
    return bool(int.from_bytes(data[20:24], "little") & 1)


def kind(data: bytes) -> str:
    return chr(data[4])


# ---- servers ----------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerThread:
    """``create_app(config)`` under a real uvicorn on 127.0.0.1:<free port> (or ``host``, e.g.
    a ShapedLink's server_addr, tests/support/netlab.py), in a thread. ``port``: a given port
    (a server restarted where its viewers expect it); else the kernel picks one."""

    def __init__(self, config, host: str = "127.0.0.1", port: int = 0):
        from server.app import create_app

        self.config = config
        self.host = host
        # bound here and handed to uvicorn, so no other test process (pytest-xdist runs two) can
        # take the port between choosing it and listening on it
        self.socket = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
        self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.socket.bind((host, port))
        self.port = self.socket.getsockname()[1]
        config.port = self.port
        self.app = create_app(config)
        from server.serving import uvicorn_config

        ucfg = uvicorn_config(self.app, config, host=host, port=self.port, log_level="warning",
                              timeout_graceful_shutdown=2)
        self.server = uvicorn.Server(ucfg)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.socket]}, daemon=True)

    @property
    def http(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> "ServerThread":
        self.thread.start()
        wait_for(lambda: self.server.started or not self.thread.is_alive(), timeout=60, what="the server to start")
        if not self.server.started:
            raise RuntimeError("server did not start (its thread ended)")
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.socket.close()

    def get(self, path: str, headers: dict | None = None):
        return http_json(self.http + path, headers=headers)

    def post(self, path: str, body: dict, headers: dict | None = None):
        return http_json(self.http + path, body, headers=headers)


def http_json(url: str, body: dict | None = None, headers: dict | None = None):
    """(status, parsed JSON or text)."""
    data = None if body is None else json.dumps(body).encode()
    h = {"Content-Type": "application/json"} if data else {}
    h.update(headers or {})
    req = urllib.request.Request(url, data=data, headers=h, method="POST" if data is not None else "GET")
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(req, timeout=10) as r:
            raw, status = r.read(), r.status
    except urllib.error.HTTPError as e:
        raw, status = e.read(), e.code
    try:
        return status, json.loads(raw)
    except json.JSONDecodeError:
        return status, raw.decode(errors="replace")


class ServerProcess:
    """``tele360 serve ARGS`` in a subprocess (for the SIGKILL test), on 127.0.0.1 or ``host``
    (e.g. a ShapedLink's server_addr, tests/support/netlab.py)."""

    def __init__(self, *args: str, env: dict | None = None, host: str = "127.0.0.1", pythonpath: str | None = None):
        # pythonpath: a folder searched before this checkout, e.g. another version of server/ to
        # compare; the server runs in it (`python -m` puts its working folder first on the path)
        e = {**os.environ, **(env or {}), "PYTHONPATH": f"{pythonpath}{os.pathsep}{ROOT}" if pythonpath else str(ROOT)}
        self.host = host
        self.proc = subprocess.Popen([sys.executable, "-m", "tele360", "serve", "--host", host, "--port", "0",
                                      *args],
                                     cwd=pythonpath or ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
        self.lines: list[str] = []
        self.port = None
        deadline = time.monotonic() + 60
        while self.port is None:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError("server exited:\n" + "".join(self.lines))
            self.lines.append(line)
            m = re.search(rf"listening on http://{re.escape(host)}:(\d+)", line)
            if m:
                self.port = int(m.group(1))
            if time.monotonic() > deadline:
                raise RuntimeError("server did not start:\n" + "".join(self.lines))
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def ws(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def http(self) -> str:
        return f"http://{self.host}:{self.port}"

    def kill(self, sig=signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        self.proc.wait(10)


# ---- clients ----------------------------------------------------------------------------
def open_viewer(url: str, origin: str | None = None, rcvbuf: int | None = None, **kw):
    sock = None
    if rcvbuf is not None:
        host, port = url.split("//", 1)[1].split("/", 1)[0].split(":")
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.connect((host, int(port)))
    return connect(url, compression=None, max_size=None, proxy=None, origin=origin, sock=sock,
                   open_timeout=10, close_timeout=kw.pop("close_timeout", 1), **kw).__enter__()  # (closed explicitly by the tests)


def open_producer(url: str, token: str | None = TOKEN, **kw):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return connect(url, compression=None, max_size=None, proxy=None, additional_headers=headers, open_timeout=10,
                   **kw).__enter__()


def close_of(ws, timeout: float = 20.0) -> tuple[int | None, str]:
    """Read until the server closes; (code, reason)."""
    try:
        while True:
            ws.recv(timeout=timeout)
    except ConnectionClosed as e:
        return (e.rcvd.code, e.rcvd.reason) if e.rcvd else (None, "")
    except TimeoutError:
        return None, "timeout"


def recv_until_quiet(ws, quiet: float = 0.4, limit: int = 10_000) -> list[bytes]:
    out = []
    try:
        while len(out) < limit:
            m = ws.recv(timeout=quiet)
            out.append(m)
    except TimeoutError:
        pass
    return out


def recv_through(ws, frame, quiet: float = 0.3, timeout: float = 30.0, last_read: bytes | None = None) -> list[bytes]:
    """Read until frame record ``frame`` has arrived and nothing follows it for ``quiet``
    seconds (the last frame a paused or ended stream sends; a looping stream may send the
    same index again first); every message read, in order. ``frame``: an index, or a
    function giving it (a paused cursor's frame_index: a pause answer can name the frame
    before one already on its way). ``last_read``: the message read before this call, in
    case it was that frame already. The wait is for the frame, however long it takes (up to
    ``timeout``), not for a gap in the traffic."""
    target = frame if callable(frame) else (lambda: frame)
    out = []
    deadline = time.monotonic() + timeout
    while True:
        last = out[-1] if out else last_read
        at_frame = isinstance(last, bytes) and kind(last) in "FD" and frame_index(last) == target()
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"timed out after {timeout:g} s waiting for frame {target()} "
                                 f"(got {[frame_index(m) for m in out if isinstance(m, bytes) and kind(m) in 'FD']})")
        try:
            out.append(ws.recv(timeout=min(quiet, left) if at_frame else min(1.0, left)))
        except TimeoutError:
            if at_frame:
                return out


def recv_n(ws, n: int, timeout: float = 30.0) -> list[bytes]:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        out.append(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
    return out


class Collector(threading.Thread):
    """Read a viewer connection in the background (optionally slowly)."""

    def __init__(self, ws, delay: float = 0.0, stop_after: int | None = None):
        super().__init__(daemon=True)
        self.ws, self.delay, self.stop_after = ws, delay, stop_after
        self.msgs: list[bytes] = []
        self.closed: tuple | None = None
        self._halt = threading.Event()

    def run(self):
        try:
            while not self._halt.is_set():
                try:
                    m = self.ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                self.msgs.append(m)
                if self.stop_after and len(self.msgs) >= self.stop_after:
                    return
                if self.delay:
                    time.sleep(self.delay)
        except ConnectionClosed as e:
            self.closed = (e.rcvd.code, e.rcvd.reason) if e.rcvd else (None, "")

    def frames(self) -> list[bytes]:
        return [m for m in self.msgs if isinstance(m, bytes) and kind(m) in "FD"]

    def stop(self):
        self._halt.set()
        self.join(5)
        self.ws.close()


# ---- raw WebSocket sockets: a Host header of our choosing, a frame header without its body ----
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
    # Byte by byte: the server may send its first WebSocket frames right after the 101, and
    # bytes read past the blank line would be lost to close_code_of (a desynced frame walk).
    resp = b""
    while not resp.endswith(b"\r\n\r\n"):
        chunk = s.recv(1)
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


def parse(data: bytes):
    return parse_record(data)[0]


# ---- a server per test ------------------------------------------------------------------
def make_config(tmp_path, **kw):
    """A ServerConfig for tests: data in tmp_path, the test token, no demo."""
    from server.config import ServerConfig

    base = dict(data_dir=tmp_path, ingest_token=TOKEN, demo=False, progress=False)
    base.update(kw)
    return ServerConfig(**base)
