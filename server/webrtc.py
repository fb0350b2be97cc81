"""WebRTC peers: aiortc peer connections whose data channel carries the same records as the
WebSocket, chunked (docs/FORMAT.md section 5.2, docs/WEBRTC_AND_DECODE.md). The signaling
route is server/routers/webrtc.py; this module holds the peers.

- :class:`WebRTCManager` admits offers (pending offers in total and per client address; a
  place on the stream is reserved through server/viewing.py until the channel opens or the
  offer times out) and answers them.
- :class:`Session` is one peer: when its data channel opens it opens a viewer through
  ``ViewingService.open_viewer`` (the same rules as a WebSocket viewer) and pumps records
  into the channel.
- Sound (docs/AUDIO.md "WebRTC viewers"): for a stream with audio (``extra.audio``) whose
  offer has an audio transceiver (recvonly), the answer carries a
  :class:`server.rtc_audio.RecordsAudioTrack` fed from the viewer's audio path, and the
  data channel carries no audio records (one sound, not two); an offer without one gets the
  audio records on the data channel, as a WebSocket viewer does.
- :class:`ChannelSender` hands a record's chunks to the channel only while its
  ``bufferedAmount`` stays under ``HIGH_WATER``; above it the sender waits for the
  ``bufferedamountlow`` event (``LOW_WATER``). Meanwhile the hub viewer's bounded queue does
  the dropping (overflow -> skip to the next keyframe), so a slow peer never slows anyone.

ICE stays where it is told: the host addresses come from the config's ``webrtc_hosts`` or
$TELE360_WEBRTC_HOSTS (default 127.0.0.1; ``*`` restores aioice's own choice), applied only
around each answer's gathering. No STUN/TURN servers are used, so nothing leaves the listed
addresses.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.exceptions import InvalidStateError

from viewer_py.format.chunks import DEFAULT_CHUNK_BYTES, chunk_record
from viewer_py.transport.ice_policy import gathering_on, rtc_configuration, server_hosts

from .background import spawn
from .config import ServerConfig
from .hub import Stream
from .limits import LogLimiter
from .link_meter import SendTimingMeter
from .rtc_audio import RecordsAudioTrack, offer_has_audio
from .viewing import Reservation, ViewerRefused, ViewingService

log = logging.getLogger("tele360.webrtc")

# Stop handing chunks to the channel above 128 KiB buffered (as TCP_NOTSENT_LOWAT bounds a
# WebSocket viewer's unsent bytes, server/config.py): what waits beyond it waits in the
# viewer's queue, where the latency budget drops it (skip to a keyframe) and the rung
# controller sees it. (1 MiB was seconds of a slow link, out of both's sight.)
HIGH_WATER = 128 << 10
LOW_WATER = 32 << 10  # resume below 32 KiB


class OfferRefused(Exception):
    """An offer cannot be admitted; ``status`` is the HTTP status the route answers."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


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
    """One peer connection and the viewer its data channel carries."""

    _ids = 0

    def __init__(self, manager: "WebRTCManager", pc: RTCPeerConnection, stream: Stream, decoded: bool,
                 client: str, playback: str | None, codec: str | None, reservation: Reservation,
                 rung: int | None = None):
        Session._ids += 1
        self.id = Session._ids
        self.manager = manager
        self.pc = pc
        self.stream = stream
        self.stream_id = stream.id
        self.decoded = decoded
        self.client = client  # the offer's client address (pending offers are capped per address)
        self.playback = playback  # a per-viewer playback session id (server/playback.py), if any
        self.codec = None if decoded else codec  # the rendition (None: the primary)
        self.reservation = reservation  # the stream's place, held until the channel opens
        self.rung = rung  # ?rung= (None: the server picks, server/adaptation.py)
        self.viewer = None
        self.audio_track: RecordsAudioTrack | None = None  # the sound as an RTP track (None: as records)
        self.sender: ChannelSender | None = None
        self.task: asyncio.Task | None = None
        self.created = time.time()
        self.closed = False

    async def pump(self, channel) -> None:
        """Viewer -> data channel until either side ends."""
        viewing = self.manager.viewing
        try:
            async with viewing.open_viewer(self.stream, transport="webrtc", codec=self.codec, decoded=self.decoded,
                                           session=self.playback, client=self.client,
                                           reservation=self.reservation, rung=self.rung) as v:
                self.viewer = v.viewer
                self.sender = ChannelSender(channel, self.manager.chunk_bytes)
                # the viewer's reports come as text messages on the same channel (as on the WebSocket)
                channel.on("message", lambda m: v.report_text(m[:4096]) if isinstance(m, str) else None)
                meter = SendTimingMeter()  # (SCTP has no TCP_INFO: a send that waited for room measured the path)
                track = self.audio_track
                if track is not None:
                    v.viewer.audio_path = "webrtc-track"
                while True:
                    item = await v.viewer.get()
                    if track is not None and item.kind == "audio":
                        track.push(item.data)  # (decoded at once, paced by the track: never blocks)
                        v.sent(item)
                        continue
                    t0, before = time.perf_counter(), channel.bufferedAmount
                    await self.sender.send(item.data)
                    send_s = time.perf_counter() - t0
                    v.sent(item, send_s, meter.sample(len(item.data), send_s, channel.bufferedAmount, before))
        except ViewerRefused as e:
            log.warning("webrtc session %s: %s", self.id, e)
        except (ConnectionAbortedError, InvalidStateError, ConnectionError):
            pass
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("webrtc session %s: sending failed", self.id)
        finally:
            self.viewer = None
            if not self.closed:
                spawn(self.close(), name=f"webrtc-close:{self.id}")

    @property
    def pending(self) -> bool:
        """Answered, data channel not open yet."""
        return self.task is None and not self.closed

    async def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.task is not None and self.task is not asyncio.current_task():
            self.task.cancel()  # (open_viewer's exit releases the viewer and its cursor)
        self.reservation.release()
        if self.audio_track is not None:
            self.audio_track.stop()  # (its recv wakes and ends: the sender's loop stops)
        with contextlib.suppress(Exception):
            await self.pc.close()
        self.manager.sessions.pop(self.id, None)

    @property
    def audio_path(self) -> str | None:
        """How this peer gets the stream's sound: "webrtc-track", "records" (on the data
        channel) or None (the stream has none)."""
        if self.audio_track is not None:
            return "webrtc-track"
        return "records" if _has_audio(self.stream) else None

    def stats(self) -> dict:
        return {"id": self.id, "stream": self.stream_id, "decoded": self.decoded, "codec": self.codec,
                "connection": self.pc.connectionState,
                "records": self.sender.records if self.sender else 0,
                "bytes": self.sender.bytes if self.sender else 0,
                "backpressure_waits": self.sender.waits if self.sender else 0,
                "audio_path": self.audio_path,
                "audio_track": self.audio_track.stats() if self.audio_track else None,
                "viewer": self.viewer.stats() if self.viewer else None}


class WebRTCManager:
    """The server's peer connections."""

    def __init__(self, viewing: ViewingService, config: ServerConfig):
        self.viewing = viewing
        self.config = config
        self.chunk_bytes = DEFAULT_CHUNK_BYTES
        self.sessions: dict[int, Session] = {}
        self.hosts = server_hosts(config.webrtc_hosts)  # ICE host addresses (viewer_py/transport/ice_policy.py)
        self.refused = 0
        self.log_limited = LogLimiter(log)

    # ---- admission ------------------------------------------------------------------------
    def pending(self, stream_id: str | None = None, client: str | None = None) -> int:
        return sum(1 for s in self.sessions.values() if s.pending
                   and (stream_id is None or s.stream_id == stream_id) and (client is None or s.client == client))

    def admit(self, stream: Stream, client: str, playback: str | None = None) -> Reservation:
        """A place for a new offer for ``stream`` from ``client`` (a viewer of the playback
        session ``playback``, if given). OfferRefused: too many pending offers, in total or
        from this client address; ViewerRefused: the stream's viewer limit (counting
        reserved places) or its playback sessions' (server/viewing.py). Synchronous with
        the reservation (no await between)."""
        cfg = self.config
        total, per_client = cfg.max_pending_offers, cfg.max_pending_offers_per_client
        if self.pending() >= total:
            self._refuse(503, f"the server has {total} WebRTC offers waiting to connect: try again later", client)
        if self.pending(client=client) >= per_client:
            self._refuse(429, f"{per_client} WebRTC offers from {client} are still waiting to connect: "
                              "connect them (or wait for them to time out) first", client)
        try:
            return self.viewing.reserve(stream, playback, client)
        except ViewerRefused as e:  # (the route answers it as it answers the other viewer refusals)
            self._note_refusal(e.reason, str(e), client)
            raise

    def _refuse(self, status: int, msg: str, client: str) -> None:
        self._note_refusal(status, msg, client)
        raise OfferRefused(status, msg)

    def _note_refusal(self, why: "int | str", msg: str, client: str) -> None:
        self.refused += 1
        self.log_limited(logging.WARNING, f"offer-refused:{client}", "webrtc offer refused",
                         {"client": client, "status": why, "reason": msg})

    async def answer(self, sdp: str, type_: str, stream: Stream, decoded: bool, client: str,
                     playback: str | None, codec: str | None, reservation: Reservation,
                     rung: int | None = None) -> RTCSessionDescription:
        """The answer to an admitted offer (``reservation``: its place, from :meth:`admit`)."""
        pc = RTCPeerConnection(rtc_configuration())
        session = Session(self, pc, stream, decoded, client, playback, codec, reservation, rung)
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
            if _has_audio(stream) and offer_has_audio(sdp):
                audio = (stream.header.extra or {})["audio"]
                session.audio_track = RecordsAudioTrack(int(audio.get("channels") or 1), int(audio.get("bitrate") or 0))
                pc.addTrack(session.audio_track)  # (into the offer's audio transceiver: sendonly in the answer)
            with gathering_on(self.hosts):  # aiortc gathers in setLocalDescription, on these addresses only
                await pc.setLocalDescription(await pc.createAnswer())
        except Exception:
            await session.close()
            raise
        # An offer whose channel never opens would hold its sockets (and its place) forever.
        timeout = self.config.offer_timeout_s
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


def _has_audio(stream: Stream) -> bool:
    return isinstance((stream.header.extra or {}).get("audio"), dict)


def check_offer_sdp(sdp: str) -> None:
    """Refuse, before aiortc sees it, an offer it would accept and then fail on in a task of
    its own (an AssertionError per connection, nothing to answer the client with): exactly
    what a data-channel peer needs must be there, and besides it at most one audio section
    (the sound's track, docs/AUDIO.md). Raises ValueError saying what is not."""
    from aiortc.sdp import SessionDescription

    try:
        desc = SessionDescription.parse(sdp)
    except Exception as e:  # noqa: BLE001 - the parser raises whatever the text provokes
        raise ValueError(f"the SDP does not parse ({type(e).__name__}: {str(e)[:160]})") from None
    apps = [m for m in desc.media if m.kind == "application"]
    audio = [m for m in desc.media if m.kind == "audio"]
    if len(apps) != 1 or len(audio) > 1 or len(desc.media) != 1 + len(audio):
        raise ValueError("the offer must hold one m=application section (a data channel) and at most one "
                         "m=audio (the sound), nothing else")
    if audio and (audio[0].dtls is None or not audio[0].dtls.fingerprints or audio[0].ice is None
                  or not audio[0].ice.usernameFragment):
        raise ValueError("the offer's m=audio section has no DTLS fingerprint or ICE credentials")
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
