"""WebRTC client (aiortc): offer -> ``POST /offer`` -> answer -> a data channel of chunked
records (docs/FORMAT.md section 5.2), reassembled into whole records.

    async for data in webrtc_records("http://127.0.0.1:8360", "demo", decoded=False):
        rec, _ = parse_record(data)

    for data in iter_webrtc_records("http://127.0.0.1:8360", "demo", max_records=100):
        ...

The chunk format is viewer_py/format/chunks.py and the ICE host policy
viewer_py/transport/ice_policy.py, both shared with the server so that both ends agree: ICE
gathers only on the addresses of :func:`ice_policy.client_hosts` (``hosts=``, else
$TELE360_WEBRTC_HOSTS, else loopback for a loopback server) and no STUN/TURN server is
contacted.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import urllib.error
import urllib.request
from urllib.parse import urlencode, urlsplit
from typing import AsyncIterator, Iterable, Iterator

from aiortc import RTCPeerConnection, RTCSessionDescription

from ..format.chunks import (  # noqa: F401  (the chunk format lives in viewer_py/format; re-exported)
    CHUNK_HEADER, CHUNK_HEADER_SIZE, DEFAULT_CHUNK_BYTES, MAX_CHUNK_COUNT, ChunkAssembler, ChunkError, chunk_record,
)
from .ice_policy import client_hosts, gathering_on, is_loopback, rtc_configuration
from .ws_client import DEFAULT_MAX_QUEUE, ClientStats, RecordQueue, _ThreadedIterator

# aioice logs every ICE check at INFO; keep that out of our logs unless someone asked for it.
if logging.getLogger("aioice").level == logging.NOTSET:
    logging.getLogger("aioice").setLevel(logging.WARNING)


class SignalingError(ConnectionError):
    """The server refused the offer (HTTP status and its message)."""

    def __init__(self, status: int, message: str):
        super().__init__(f"POST /offer: HTTP {status}: {message}")
        self.status = status


def _post_json(url: str, body: dict, timeout: float) -> dict:
    req = urllib.request.Request(url, json.dumps(body).encode(), {"Content-Type": "application/json"}, method="POST")
    # A loopback server is never reached through an HTTP proxy from the environment.
    handlers = [urllib.request.ProxyHandler({})] if is_loopback(urlsplit(url).hostname or "") else []
    try:
        with urllib.request.build_opener(*handlers).open(req, timeout=timeout) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        try:
            detail = json.loads(e.read()).get("detail", "")
        except Exception:
            detail = e.reason
        raise SignalingError(e.code, str(detail)) from None


async def connect(base_url: str, stream: str, *, decoded: bool = False, timeout: float = 15.0,
                  label: str = "tele360", hosts: "str | Iterable[str] | None" = None,
                  on_message=None, codec: str | None = None, rung: int | None = None,
                  on_track=None) -> tuple[RTCPeerConnection, object]:
    """Open a peer connection to ``base_url`` (``http://HOST:PORT``) for ``stream``; return
    (pc, channel) once the data channel is open. Raises TimeoutError / SignalingError.
    ``codec``: the stream's rendition in that codec (``POST /offer?codec=``; None: the
    primary); a codec the stream has none in is a SignalingError (HTTP 406). ``rung``: pin
    that rung of a bitrate ladder (``?rung=``; 406 for one the stream lacks).
    ``hosts``: the local addresses ICE may use (see :func:`client_hosts`).
    ``on_message``: the channel's message handler, registered before the channel opens (the
    server sends the header at once: a handler added after ``open`` can miss it).
    ``on_track``: given, the offer has a recvonly audio transceiver and ``on_track(track)``
    gets the stream's sound as an aiortc audio track (docs/AUDIO.md "WebRTC viewers"); the
    data channel then carries no audio records. Without it the sound comes as records."""
    gather_on = client_hosts(base_url, hosts)
    pc = RTCPeerConnection(rtc_configuration())
    channel = pc.createDataChannel(label, ordered=True)
    if on_track is not None:
        pc.addTransceiver("audio", direction="recvonly")
        pc.on("track", lambda track: on_track(track) if track.kind == "audio" else None)
    if on_message is not None:
        channel.on("message", on_message)
    opened = asyncio.Event()
    channel.on("open", opened.set)
    try:
        with gathering_on(gather_on):
            await pc.setLocalDescription(await pc.createOffer())
        body = {"sdp": pc.localDescription.sdp, "type": pc.localDescription.type, "stream": stream, "decoded": bool(decoded)}
        query = {k: v for k, v in (("codec", codec), ("rung", rung)) if v is not None and v != ""}
        offer_url = base_url.rstrip("/") + "/offer" + (f"?{urlencode(query)}" if query else "")
        answer = await asyncio.to_thread(_post_json, offer_url, body, timeout)
        await pc.setRemoteDescription(RTCSessionDescription(sdp=answer["sdp"], type=answer["type"]))
        await asyncio.wait_for(opened.wait(), timeout)
    except asyncio.TimeoutError:
        state = (pc.iceConnectionState, pc.connectionState)
        await pc.close()
        raise TimeoutError(f"WebRTC: data channel did not open within {timeout} s (ICE, connection state: {state})") from None
    except BaseException:
        await pc.close()
        raise
    return pc, channel


async def webrtc_records(base_url: str, stream: str, *, decoded: bool = False, timeout: float = 15.0,
                         max_queue: int = DEFAULT_MAX_QUEUE, latency_budget_s: float | None = None,
                         stats: ClientStats | None = None,
                         hosts: "str | Iterable[str] | None" = None, codec: str | None = None,
                         rung: int | None = None) -> AsyncIterator[bytes]:
    """Whole records from the server's data channel (of the ``codec`` rendition, None: the
    primary; of ``rung``, None: the server picks), until the connection ends. (No viewer
    reports: the server does not read the data channel.) ``max_queue``, ``latency_budget_s``:
    the queue's bounds (viewer_py/transport/ws_client.py; no time bound by default, as
    ws_records)."""
    stats = stats or ClientStats()
    rq = RecordQueue(max_queue, stats, latency_budget_s)
    asm = ChunkAssembler()
    ended = asyncio.Event()
    errors: list[BaseException] = []

    def on_message(msg):
        try:
            data = asm.push(msg)
        except ChunkError as e:
            errors.append(e)
            ended.set()
            rq._event.set()
            return
        if data is not None:
            rq.put(data)

    pc, channel = await connect(base_url, stream, decoded=decoded, timeout=timeout, hosts=hosts,
                                on_message=on_message, codec=codec, rung=rung)
    stats.connects += 1

    def on_end(*_):
        ended.set()
        rq._event.set()

    channel.on("close", on_end)

    @pc.on("connectionstatechange")
    def on_state():
        if pc.connectionState in ("failed", "closed"):
            on_end()

    try:
        while True:
            if rq.q:
                yield rq.popleft()
                continue
            if ended.is_set():
                break
            rq._event.clear()
            await rq._event.wait()
        if errors:
            raise errors[0]
    finally:
        with contextlib.suppress(Exception):
            await pc.close()


def iter_webrtc_records(base_url: str, stream: str, *, max_records: int | None = None, **kwargs) -> Iterator[bytes]:
    """Synchronous wrapper of :func:`webrtc_records` (an iterator with ``close()``)."""
    return _ThreadedIterator(lambda: webrtc_records(base_url, stream, **kwargs), max_records)
