"""WebRTC transport: FastAPI signaling (``POST /offer``) and aiortc data channels carrying
the same records as the WebSocket, chunked (docs/FORMAT.md section 5.2,
docs/WEBRTC_AND_DECODE.md).

Signaling: the client creates an ordered, reliable data channel (any label; "tele360" by
convention), gathers its candidates (no trickle ICE), and posts

    POST /offer  {"sdp": "...", "type": "offer", "stream": "demo", "decoded": false}

The answer is ``{"sdp": "...", "type": "answer"}`` with the server's candidates in it.
When the channel opens the server subscribes a hub viewer (``decoded`` true: a
server-decoded viewer, server/server_decode.py) and sends the stream header, the cached GOP,
then live frames, each record split into chunks.

Backpressure: a record's chunks are handed to the channel only while its
``bufferedAmount`` stays under ``HIGH_WATER``; above it the sender waits for the
``bufferedamountlow`` event (``LOW_WATER``). Meanwhile the hub viewer's bounded queue does
the dropping (overflow -> skip to the next keyframe), so a slow peer never slows anyone.

ICE stays where it is told: aioice gathers host candidates on every interface but loopback by
default; here ``get_host_addresses`` is replaced by the configured list (config attribute
``webrtc_hosts`` or the environment variable ``TELE360_WEBRTC_HOSTS``, comma separated;
default ``127.0.0.1``; ``*`` restores aioice's own choice). No STUN/TURN servers are used
(aiortc would otherwise contact stun.l.google.com), so nothing leaves the listed addresses.
For a browser in a network namespace list the namespace's veth address (see
docs/WEBRTC_AND_DECODE.md).
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from typing import Any

from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.exceptions import InvalidStateError
from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel

from viewer_py.transport.webrtc_client import (  # noqa: F401  (re-exported)
    CHUNK_HEADER, CHUNK_HEADER_SIZE, DEFAULT_CHUNK_BYTES, ENV_HOSTS, ChunkAssembler, ChunkError, chunk_record,
    ice_hosts, parse_hosts, rtc_configuration, set_ice_hosts,
)

log = logging.getLogger("tele360.webrtc")

HIGH_WATER = 1 << 20  # stop handing chunks to the channel above 1 MiB buffered
LOW_WATER = 256 << 10  # resume below 256 KiB
OFFER_WAIT_S = 120.0  # how long an offer waits for a stream that is still preparing


def ice_hosts_from(config: Any = None) -> "str | list[str] | None":
    """The configured addresses: ``config.webrtc_hosts``, else $TELE360_WEBRTC_HOSTS, else loopback."""
    v = getattr(config, "webrtc_hosts", None) if config is not None else None
    if v is None:
        v = os.environ.get(ENV_HOSTS)
    return v


set_ice_hosts(ice_hosts_from())  # safe default at import: loopback only unless configured


# ---- sending -------------------------------------------------------------------------------
class ChannelSender:
    """Sends whole records as chunks on one data channel, respecting ``bufferedAmount``."""

    def __init__(self, channel, chunk_bytes: int = DEFAULT_CHUNK_BYTES, high_water: int = HIGH_WATER,
                 low_water: int = LOW_WATER):
        self.channel = channel
        self.chunk_bytes = chunk_bytes
        self.high_water = high_water
        self._low = asyncio.Event()
        self._next_id = 0
        self.records = 0
        self.bytes = 0
        self.waits = 0
        channel.bufferedAmountLowThreshold = low_water
        channel.on("bufferedamountlow", self._low.set)
        channel.on("close", self._low.set)

    async def _room(self) -> None:
        while self.channel.bufferedAmount > self.high_water:
            if self.channel.readyState != "open":
                raise InvalidStateError
            self._low.clear()
            self.waits += 1
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._low.wait(), 1.0)

    async def send(self, data: bytes) -> None:
        rid = self._next_id
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF
        for chunk in chunk_record(data, rid, self.chunk_bytes):
            await self._room()
            if self.channel.readyState != "open":
                raise InvalidStateError
            self.channel.send(chunk)
        self.records += 1
        self.bytes += len(data)


# ---- sessions --------------------------------------------------------------------------------
class Session:
    _ids = 0

    def __init__(self, manager: "WebRTCManager", pc: RTCPeerConnection, stream_id: str, decoded: bool):
        Session._ids += 1
        self.id = Session._ids
        self.manager = manager
        self.pc = pc
        self.stream_id = stream_id
        self.decoded = decoded
        self.viewer = None
        self.sender: ChannelSender | None = None
        self.task: asyncio.Task | None = None
        self.created = time.time()
        self.closed = False

    async def pump(self, channel) -> None:
        """Hub viewer -> data channel until either side ends."""
        hub = self.manager.hub
        stream = hub.get(self.stream_id)
        if stream is None:
            await self.close()
            return
        if self.decoded:
            from ..server_decode import subscribe_decoded

            self.viewer = await subscribe_decoded(hub, stream, transport="webrtc")
        else:
            self.viewer = stream.subscribe(transport="webrtc", decoded=False)
        self.sender = ChannelSender(channel, self.manager.chunk_bytes)
        try:
            while True:
                item = await self.viewer.get()
                await self.sender.send(item.data)
                self.viewer.mark_sent(item)
        except (ConnectionAbortedError, InvalidStateError, ConnectionError):
            pass
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("webrtc session %s: sending failed", self.id)
        finally:
            self._unsubscribe()
            if not self.closed:
                asyncio.ensure_future(self.close())

    def _unsubscribe(self) -> None:
        v, self.viewer = self.viewer, None
        if v is not None:
            v.stream.unsubscribe(v)

    async def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.task is not None and self.task is not asyncio.current_task():
            self.task.cancel()
        self._unsubscribe()
        with contextlib.suppress(Exception):
            await self.pc.close()
        self.manager.sessions.pop(self.id, None)

    def stats(self) -> dict:
        return {"id": self.id, "stream": self.stream_id, "decoded": self.decoded,
                "connection": self.pc.connectionState,
                "records": self.sender.records if self.sender else 0,
                "bytes": self.sender.bytes if self.sender else 0,
                "backpressure_waits": self.sender.waits if self.sender else 0,
                "viewer": self.viewer.stats() if self.viewer else None}


class WebRTCManager:
    """The server's peer connections (kept on ``app.state.webrtc``)."""

    def __init__(self, hub, config: Any = None):
        self.hub = hub
        self.config = config
        self.chunk_bytes = int(getattr(config, "webrtc_chunk_bytes", None) or DEFAULT_CHUNK_BYTES)
        self.sessions: dict[int, Session] = {}
        self.hosts = parse_hosts(ice_hosts_from(config))

    async def answer(self, sdp: str, type_: str, stream_id: str, decoded: bool) -> RTCSessionDescription:
        pc = RTCPeerConnection(rtc_configuration())
        session = Session(self, pc, stream_id, decoded)
        self.sessions[session.id] = session

        @pc.on("datachannel")
        def on_datachannel(channel):
            if session.task is not None:
                return  # one stream per peer connection: extra channels stay idle

            def start():
                if session.task is None and not session.closed:
                    session.task = asyncio.ensure_future(session.pump(channel))

            if channel.readyState == "open":
                start()
            else:
                channel.on("open", start)

        @pc.on("connectionstatechange")
        async def on_state():
            if pc.connectionState in ("failed", "closed"):
                await session.close()

        try:
            await pc.setRemoteDescription(RTCSessionDescription(sdp=sdp, type=type_))
            with ice_hosts(self.hosts):  # aiortc gathers in setLocalDescription
                await pc.setLocalDescription(await pc.createAnswer())
        except Exception:
            await session.close()
            raise
        # No data channel in the offer would leave a useless connection behind.
        asyncio.get_running_loop().call_later(30.0, self._reap, session)
        return pc.localDescription

    def _reap(self, session: Session) -> None:
        if session.task is None and not session.closed:
            log.info("webrtc session %s: no data channel opened within 30 s, closing", session.id)
            asyncio.ensure_future(session.close())

    async def close_all(self) -> None:
        await asyncio.gather(*(s.close() for s in list(self.sessions.values())), return_exceptions=True)

    def stats(self) -> list[dict]:
        return [s.stats() for s in self.sessions.values()]


def get_manager(app) -> WebRTCManager:
    m = getattr(app.state, "webrtc", None)
    if m is None:
        m = WebRTCManager(app.state.hub, getattr(app.state, "config", None))
        app.state.webrtc = m
    return m


@contextlib.asynccontextmanager
async def lifespan(app):
    """Merged into the app's lifespan by ``include_router``: closes every peer connection and
    server decoder at shutdown."""
    try:
        yield
    finally:
        m = getattr(app.state, "webrtc", None)
        if m is not None:
            await m.close_all()
        hub = getattr(app.state, "hub", None)
        if hub is not None:
            from ..server_decode import close_all

            close_all(hub)


router = APIRouter(lifespan=lifespan)


class Offer(BaseModel):
    sdp: str
    type: str = "offer"
    stream: str
    decoded: bool = False


@router.post("/offer")
async def offer(body: Offer, request: Request) -> dict:
    if body.type != "offer":
        raise HTTPException(400, f"expected an SDP offer, got type {body.type!r}")
    if "m=application" not in body.sdp:
        raise HTTPException(400, "the offer has no data channel (m=application): create one before createOffer()")
    state = request.app.state
    hub = state.hub
    from ..config import valid_name

    if not valid_name(body.stream):
        raise HTTPException(400, "invalid stream name: use 1-64 characters of A-Z a-z 0-9 _ -")
    sources = getattr(state, "sources", None)
    if sources is not None:  # the demo may still be preparing: wait for it like /ws does
        from ..sources import find_stream

        stream = await find_stream(hub, sources, body.stream, wait_s=OFFER_WAIT_S)
    else:
        stream = hub.get(body.stream)
    if stream is None:
        raise HTTPException(404, f"no stream {body.stream!r}")
    limit = getattr(getattr(request.app.state, "config", None), "max_viewers_per_stream", None)
    if limit is not None:
        from ..server_decode import registry

        dec = registry(hub).decoders.get(body.stream)
        if len(stream.viewers) + (len(dec.fanout.viewers) if dec else 0) >= limit:
            raise HTTPException(503, f"stream {body.stream!r} already has {limit} viewers")
    try:
        desc = await get_manager(request.app).answer(body.sdp, body.type, body.stream, body.decoded)
    except ValueError as e:
        raise HTTPException(400, f"bad offer: {e}") from e
    return {"sdp": desc.sdp, "type": desc.type}
