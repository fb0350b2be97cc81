"""WebRTC transport: FastAPI signaling (``POST /offer``) and aiortc data channels carrying
the same records as the WebSocket, chunked (docs/FORMAT.md section 5.2,
docs/WEBRTC_AND_DECODE.md).

Signaling: the client creates an ordered, reliable data channel (any label; "tele360" by
convention), gathers its candidates (no trickle ICE), and posts

    POST /offer[?session=ID][&codec=CODEC]  {"sdp": "...", "type": "offer", "stream": "demo", "decoded": false}

The answer is ``{"sdp": "...", "type": "answer"}`` with the server's candidates in it.
When the channel opens the server subscribes a hub viewer (``decoded`` true: a
server-decoded viewer, server/server_decode.py) and sends the stream header, the cached GOP,
then live frames, each record split into chunks. ``?codec=vp9`` picks a rendition
(docs/FORMAT.md 6.1) as ``/ws/NAME?codec=vp9`` does (``Stream.require_rendition``): an
unknown one is answered 406 naming those the stream has; server decoding reads the primary.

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
from typing import Annotated, Any

from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.exceptions import InvalidStateError
from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.requests import HTTPConnection
from pydantic import BaseModel, Field

from viewer_py.format.chunks import (  # noqa: F401  (re-exported)
    CHUNK_HEADER, CHUNK_HEADER_SIZE, DEFAULT_CHUNK_BYTES, ChunkAssembler, ChunkError, chunk_record,
)
from viewer_py.transport.webrtc_client import (  # noqa: F401  (re-exported)
    ENV_HOSTS, ice_hosts, parse_hosts, rtc_configuration, set_ice_hosts,
)

from ..background import spawn
from ..deps import HubDep
from ..hub import NoRendition
from ..limits import LogLimiter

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

    def __init__(self, manager: "WebRTCManager", pc: RTCPeerConnection, stream_id: str, decoded: bool,
                 client: str = "?", playback: str | None = None, codec: str | None = None):
        Session._ids += 1
        self.id = Session._ids
        self.manager = manager
        self.pc = pc
        self.stream_id = stream_id
        self.decoded = decoded
        self.client = client  # the offer's client address (pending offers are capped per address)
        self.playback = playback  # a per-viewer playback session id (server/playback.py), if any
        self.codec = None if decoded else codec  # the rendition (None: the primary)
        self.psession = None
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
        limit = getattr(self.manager.config, "max_viewers_per_stream", None)
        if limit is not None and self.manager.count_viewers(stream, exclude=self) >= limit:
            # Checked again when the channel opens (the offer only reserved a place).
            log.warning("webrtc session %s: stream %s is full (%d viewers): closing", self.id, self.stream_id, limit)
            await self.close()
            return
        from ..playback import MAX_DECODED_SESSIONS, SessionError, decoded_sessions, open_session

        wanted = self.playback
        if self.decoded and decoded_sessions(hub) >= MAX_DECODED_SESSIONS:
            wanted = None  # decoding is costly: beyond the limit, watch the shared playback
        try:
            self.psession = open_session(stream, wanted)
        except SessionError as e:
            log.warning("webrtc session %s: %s", self.id, e)
            await self.close()
            return
        source = stream if self.psession is None else self.psession.stream
        rendition = source.rendition(self.codec)
        if rendition is None:  # (a session's player failed to open a rendition's file)
            log.warning("webrtc session %s: stream %s has no %s rendition here", self.id, self.stream_id, self.codec)
            await self.close()
            return
        if self.decoded:
            from ..server_decode import subscribe_decoded

            self.viewer = await subscribe_decoded(hub, source, transport="webrtc")
            if self.psession is not None:
                self.psession.decoded_viewers += 1
        else:
            self.viewer = rendition.subscribe(transport="webrtc", decoded=False)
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
                spawn(self.close(), name=f"webrtc-close:{self.id}")

    def _unsubscribe(self) -> None:
        v, self.viewer = self.viewer, None
        if v is not None:
            v.stream.unsubscribe(v)
        ps, self.psession = self.psession, None
        if ps is not None:
            if self.decoded:
                ps.decoded_viewers -= 1
            from ..playback import sessions_of

            stream = self.manager.hub.get(self.stream_id)
            reg = sessions_of(stream) if stream is not None else None
            if reg is not None:
                reg.release(ps)

    @property
    def pending(self) -> bool:
        """Answered, data channel not open yet."""
        return self.task is None and not self.closed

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
        return {"id": self.id, "stream": self.stream_id, "decoded": self.decoded, "codec": self.codec,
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
        self.refused = 0
        self.log_limited = LogLimiter(log)

    # ---- admission ------------------------------------------------------------------------
    def pending(self, stream_id: str | None = None, client: str | None = None) -> int:
        return sum(1 for s in self.sessions.values() if s.pending
                   and (stream_id is None or s.stream_id == stream_id) and (client is None or s.client == client))

    def count_viewers(self, stream, exclude: "Session | None" = None) -> int:
        """Viewers of ``stream`` on every transport plus the offers reserved for it."""
        from .ws import connected_viewers

        return connected_viewers(self.hub, stream) + sum(
            1 for s in self.sessions.values() if s.pending and s.stream_id == stream.id and s is not exclude)

    def admit(self, stream, client: str) -> None:
        """Raise HTTPException unless a new offer for ``stream`` from ``client`` fits: pending
        offers in total and per client address, and the stream's viewer limit (counting
        pending offers). Synchronous with the reservation that follows (no await between)."""
        cfg = self.config
        total = int(getattr(cfg, "max_pending_offers", 32))
        per_client = int(getattr(cfg, "max_pending_offers_per_client", 4))
        limit = getattr(cfg, "max_viewers_per_stream", None)
        if self.pending() >= total:
            self._refuse(503, f"the server has {total} WebRTC offers waiting to connect: try again later", client)
        if self.pending(client=client) >= per_client:
            self._refuse(429, f"{per_client} WebRTC offers from {client} are still waiting to connect: "
                              "connect them (or wait for them to time out) first", client)
        if limit is not None and self.count_viewers(stream) >= limit:
            self._refuse(503, f"stream {stream.id!r} already has {limit} viewers (connected or connecting)", client)

    def _refuse(self, status: int, msg: str, client: str) -> None:
        self.refused += 1
        self.log_limited(logging.WARNING, f"offer-refused:{client}", "webrtc offer refused",
                         {"client": client, "status": status, "reason": msg})
        raise HTTPException(status, msg)

    async def answer(self, sdp: str, type_: str, stream_id: str, decoded: bool, client: str = "?",
                     playback: str | None = None, codec: str | None = None) -> RTCSessionDescription:
        pc = RTCPeerConnection(rtc_configuration())
        session = Session(self, pc, stream_id, decoded, client, playback, codec)
        self.sessions[session.id] = session

        @pc.on("datachannel")
        def on_datachannel(channel):
            if session.task is not None:
                return  # one stream per peer connection: extra channels stay idle

            def start():
                if session.task is None and not session.closed:
                    session.task = spawn(session.pump(channel), name=f"webrtc-pump:{session.id}")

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
        # An offer whose channel never opens would hold its sockets (and its place) forever.
        timeout = float(getattr(self.config, "offer_timeout_s", 30.0))
        asyncio.get_running_loop().call_later(timeout, self._reap, session, timeout)
        return pc.localDescription

    def _reap(self, session: Session, timeout: float) -> None:
        if session.pending:
            self.log_limited(logging.INFO, "offer-reaped", "webrtc session: no data channel opened in time, closing",
                             {"session": session.id, "client": session.client, "timeout_s": timeout})
            spawn(session.close(), name=f"webrtc-reap:{session.id}")

    async def close_all(self) -> None:
        await asyncio.gather(*(s.close() for s in list(self.sessions.values())), return_exceptions=True)

    def stats(self) -> list[dict]:
        return [s.stats() for s in self.sessions.values()]


def check_offer_sdp(sdp: str) -> None:
    """Refuse, before aiortc sees it, an offer it would accept and then fail on in a task of
    its own (an AssertionError per connection, nothing to answer the client with): exactly
    what a data-channel-only peer needs must be there. Raises ValueError saying what is not."""
    from aiortc.sdp import SessionDescription

    try:
        desc = SessionDescription.parse(sdp)
    except Exception as e:  # noqa: BLE001 - the parser raises whatever the text provokes
        raise ValueError(f"the SDP does not parse ({type(e).__name__}: {str(e)[:160]})") from None
    apps = [m for m in desc.media if m.kind == "application"]
    if len(apps) != 1 or len(desc.media) != 1:
        raise ValueError("the offer must hold exactly one media section, m=application (a data channel)")
    m = apps[0]
    if "DTLS/SCTP" not in (m.profile or ""):
        raise ValueError(f"the data channel must use UDP/DTLS/SCTP, not {m.profile!r}")
    if "webrtc-datachannel" not in [str(f) for f in m.fmt] and not m.sctpmap:
        raise ValueError("the m=application section is not a data channel (format webrtc-datachannel)")
    if m.sctp_port is None and not m.sctpmap:
        raise ValueError("the offer has no SCTP port (a=sctp-port)")
    if m.dtls is None or not m.dtls.fingerprints:
        raise ValueError("the offer has no DTLS fingerprint (a=fingerprint)")
    if m.dtls.role not in ("auto", "client", "server"):
        raise ValueError("the offer's DTLS role (a=setup) is not actpass, active or passive")
    if m.ice is None or not m.ice.usernameFragment or not m.ice.password:
        raise ValueError("the offer has no ICE credentials (a=ice-ufrag, a=ice-pwd)")


def get_manager(app) -> WebRTCManager:
    """``app.state.webrtc`` (create_app makes it), made here for an app of this router alone."""
    m = getattr(app.state, "webrtc", None)
    if m is None:
        m = WebRTCManager(app.state.hub, getattr(app.state, "config", None))
        app.state.webrtc = m
    return m


async def _manager(conn: HTTPConnection) -> WebRTCManager:
    return get_manager(conn.app)


async def _sources(conn: HTTPConnection) -> "dict | None":
    return getattr(conn.app.state, "sources", None)  # (None: an app of this router alone)


ManagerDep = Annotated[WebRTCManager, Depends(_manager)]
OptionalSourcesDep = Annotated[dict | None, Depends(_sources)]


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
    sdp: str = Field(max_length=64 * 1024)
    type: str = "offer"
    stream: str
    decoded: bool = False


class Answer(BaseModel):
    sdp: str
    type: str


@router.post("/offer", response_model=Answer, responses={
    400: {"description": "not an offer, no data channel, invalid stream name or unparsable SDP"},
    404: {"description": "no such stream"},
    406: {"description": "the stream has no rendition in the ?codec= asked for (the detail lists those it has)"},
    429: {"description": "this client address has too many offers waiting to connect"},
    503: {"description": "the stream is full (viewers + offers) or the server has too many offers waiting"}})
async def offer(body: Offer, request: Request, hub: HubDep, sources: OptionalSourcesDep, manager: ManagerDep,
                session: str | None = None, codec: str | None = None) -> dict:
    """WebRTC signaling: an SDP offer with a data channel in, the answer out. ``?session=ID``
    (the viewer page's own playback session) plays a recording with this viewer's cursor;
    ``?codec=CODEC`` sends that rendition (ignored with ``decoded``: server decoding reads the
    primary)."""
    if body.type != "offer":
        raise HTTPException(400, f"expected an SDP offer, got type {body.type!r}")
    if "m=application" not in body.sdp:
        raise HTTPException(400, "the offer has no data channel (m=application): create one before createOffer()")
    from ..config import valid_name

    if not valid_name(body.stream):
        raise HTTPException(400, "invalid stream name: use 1-64 characters of A-Z a-z 0-9 _ -")
    if sources is not None:  # the demo may still be preparing: wait for it like /ws does
        from ..sources import find_stream

        stream = await find_stream(hub, sources, body.stream, wait_s=OFFER_WAIT_S)
    else:
        stream = hub.get(body.stream)
    if stream is None:
        raise HTTPException(404, f"no stream {body.stream!r}")
    codec = None if body.decoded else (codec or None)
    try:
        stream.require_rendition(codec)
    except NoRendition as e:
        raise HTTPException(406, str(e)) from None
    client = request.client.host if request.client else "?"
    try:
        check_offer_sdp(body.sdp)
    except ValueError as e:
        manager.log_limited(logging.INFO, f"bad-offer:{client}", "webrtc offer refused: bad SDP",
                            {"client": client, "error": str(e)})
        raise HTTPException(400, f"bad offer: {e}") from None
    manager.admit(stream, client)
    playback = None
    if session is not None:
        from ..playback import SessionError, check_session_id

        try:
            playback = check_session_id(session)
        except SessionError as e:
            raise HTTPException(400, str(e)) from None
    try:
        desc = await manager.answer(body.sdp, body.type, body.stream, body.decoded, client, playback, codec)
    except HTTPException:
        raise
    except Exception as e:  # noqa: BLE001 - aiortc raises AssertionError & co. on malformed SDP
        manager.log_limited(logging.INFO, f"bad-offer:{client}", "webrtc offer unparsable",
                            {"client": client, "error": f"{type(e).__name__}: {e}"})
        raise HTTPException(400, f"bad offer: the SDP does not parse ({type(e).__name__}: {str(e)[:200]})") from None
    return {"sdp": desc.sdp, "type": desc.type}
