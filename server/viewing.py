"""Opening a viewer: the one service every viewer transport goes through (WebSocket
``/ws/{stream}``, WebRTC data channels, server-decoded viewers of either).

    async with viewing.open_viewer(stream, transport="ws", codec=None, decoded=False,
                                   session=None, client="203.0.113.7") as v:
        while True:
            item = await v.viewer.get()
            await send(item.data)
            v.sent(item)

What it decides, in this order (each refusal is a :class:`ViewerRefused` whose ``reason``
the routers translate into a close code or an HTTP status, and whose message a person can
act on):

1. the rendition asked for exists (``?codec=``; server decoding reads the primary);
2. the stream has a place (``--max-viewers`` counts the viewers on every transport and
   rendition, server-decoded ones and those of per-viewer playback cursors, plus the places
   :meth:`ViewingService.reserve` holds for viewers still connecting: WebRTC offers);
3. a per-viewer playback cursor (``?session=ID`` on a recording-backed stream;
   server/playback.py), unless decoding it would pass ``MAX_DECODED_SESSIONS`` (then the
   viewer watches the shared playback). Session viewers take at most
   ``config.session_places`` places (``--max-viewers`` less the ``--shared-reserve`` kept
   for viewers of the shared playback), and the sessions one client address opened at most
   ``--max-sessions-per-client`` (``client``: the connection's address, which uvicorn takes
   from ``X-Forwarded-For`` of the proxies in ``--forwarded-allow-ips``);
4. the subscription: a hub viewer of that rendition, or a server-decoded viewer
   (server/server_decode.py, one decoder per stream shared by its decoded viewers); a hub
   viewer's queue is bounded by the latency budget (``--latency-budget-ms``) and, on a
   stream with a bitrate ladder, its rung is chosen by a :class:`RungController`
   (server/adaptation.py; ``?rung=`` pins it, an unknown rung is refused).

The transport reports every send (:meth:`Viewing.sent`, with how long it took and a link
meter's sample, server/link_meter.py) and the viewer's own reports (:meth:`Viewing.report`):
that is what the controller decides on.

On exit it releases exactly what it took (subscription, cursor, reservation), whatever
happened in between.
"""
from __future__ import annotations

import collections
import contextlib
import json
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

from .adaptation import RungController
from .config import ServerConfig, valid_name
from .hub import Hub, Item, NoRendition, Stream, Viewer
from .limits import LogLimiter
from .link_meter import LinkSample
from .playback import (PlaybackSession, SessionError, check_session_id, client_limit_message, open_session,
                       sessions_of)
from .server_decode import subscribe_decoded
from .sources import Source, find_stream

log = logging.getLogger("tele360.server")

MAX_DECODED_SESSIONS = 4  # per-viewer cursors with a server decoder of their own, per server


class ViewerRefused(Exception):
    """A viewer cannot be opened. ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, message: str):
        assert reason in REASONS, reason
        super().__init__(message)
        self.reason = reason


#: Why a viewer is refused, as the routers map it (ws close code, HTTP status).
REASONS = ("bad_name", "no_stream", "source_failed", "no_rendition", "no_rung", "full", "bad_session", "no_decoder",
           "client_limit")


@dataclass
class Viewing:
    """An open viewer: what it watches and how to report what was sent."""

    viewer: Viewer
    stream: Stream  # the stream asked for (the shared one, in the hub)
    rendition: Stream  # what the viewer is subscribed to (a rendition, or a cursor's)
    session: PlaybackSession | None
    service: "ViewingService"

    def sent(self, item: Item, send_s: float = 0.0, link: LinkSample | None = None) -> None:
        """``item`` went out (``send_s``: how long the send took; ``link``: what the meter
        saw): the viewer's statistics, the stream's first-frame time, the rung controller."""
        self.viewer.mark_sent(item)
        if item.kind != "frame":
            return
        self.service.first_frame_served(self.stream.id)
        c = self.viewer.controller
        if c is not None and link is not None:
            now = time.monotonic()
            delay = self.viewer.queue_delay_ns() / 1e9
            # (no path estimate yet -- a WebRTC viewer's sends rarely wait: the rate its
            # backlog has been draining at, else that backlog would count for nothing)
            path_bps = c.capacity_bps or c.estimate_bps or c.drain_bps
            if link.backlog_bytes and path_bps:
                delay += 8 * link.backlog_bytes / path_bps  # what waits below us, at the path's rate
            # ... and in the network: after a sudden drop the bottleneck's buffer and the
            # congestion window hold most of a second while our own queue is still short
            delay += link.network_queue_s
            c.on_sample(now, delivery_bps=link.delivery_bps, app_limited=link.app_limited,
                        queue_delay_s=delay, rtt_s=link.rtt_s,
                        drained_bytes=self.viewer.bytes_sent - (link.backlog_bytes or 0))

    def report_text(self, text: str) -> None:
        """A text message from the viewer: a JSON report goes to :meth:`report`; anything
        else (or malformed JSON) is ignored."""
        try:
            data = json.loads(text)
        except ValueError:
            return
        if isinstance(data, dict) and data.get("type") == "report":
            self.report({k: data[k] for k in list(data)[:16] if isinstance(data[k], (int, float, str, bool))})

    def report(self, data: dict) -> None:
        """The viewer's own report (``{"type": "report", "fps": ..., "latency_ms": ...}``)."""
        if self.viewer.controller is not None:
            self.viewer.controller.on_report(time.monotonic(), data)
        self.viewer.report = data


class Reservation:
    """A place held on a stream for a viewer that is still connecting (a WebRTC offer whose
    data channel is not open yet). Released once, by :meth:`release` or by the
    :meth:`ViewingService.open_viewer` that uses it."""

    def __init__(self, service: "ViewingService", stream_id: str, session: bool = False):
        self.service = service
        self.stream_id = stream_id
        self.session = session  # for a viewer of a per-viewer playback session (one of its places)
        self.active = True
        service.reserved[stream_id] += 1
        if session:
            service.reserved_sessions[stream_id] += 1

    def release(self) -> None:
        if self.active:
            self.active = False
            service = self.service
            for c in (service.reserved, service.reserved_sessions) if self.session else (service.reserved,):
                c[self.stream_id] -= 1
                if c[self.stream_id] <= 0:
                    del c[self.stream_id]


class ViewingService:
    """Counts, limits and opens the viewers of one server's hub."""

    def __init__(self, hub: Hub, sources: dict[str, Source], config: ServerConfig, started_at: float):
        self.hub = hub
        self.sources = sources
        self.config = config
        self.started_at = started_at
        self.reserved: collections.Counter[str] = collections.Counter()  # stream id -> places held
        self.reserved_sessions: collections.Counter[str] = collections.Counter()  # ... of them for session viewers
        self.first_served: dict[str, float] = {}  # stream id -> seconds from startup to its first frame sent
        self._log = LogLimiter(log)  # (refusals come in floods: a few lines per kind and client)

    # ---- finding a stream -------------------------------------------------------------------
    async def find(self, stream_id: str, wait_s: float = 300.0) -> Stream:
        """The hub stream ``stream_id``, waiting up to ``wait_s`` for a source still preparing
        it (the demo's first encode). Raises ViewerRefused."""
        if not valid_name(stream_id):
            raise ViewerRefused("bad_name", "invalid stream name: use 1-64 characters of A-Z a-z 0-9 _ -")
        stream = await find_stream(self.hub, self.sources, stream_id, wait_s)
        if stream is not None:
            return stream
        src = self.sources.get(stream_id)
        if src is not None and src.state == "failed":
            raise ViewerRefused("source_failed", f"stream {stream_id} failed to start: {src.error}")
        raise ViewerRefused("no_stream", f"no stream named {stream_id}")

    # ---- counting ---------------------------------------------------------------------------
    def connected(self, stream: Stream) -> int:
        """Viewers of ``stream`` on every transport: the hub viewers of all its renditions, its
        server-decoded viewers and the viewers of its per-viewer playback cursors."""
        n = sum(len(r.viewers) for r in stream.renditions)
        decoder = self.hub.decoder_of(stream)
        if decoder is not None:
            n += len(decoder.fanout.viewers)
        sessions = sessions_of(stream)
        if sessions is not None:
            n += sessions.viewer_count()
        return n

    def count(self, stream: Stream) -> int:
        """What ``--max-viewers`` limits: connected viewers plus reserved places."""
        return self.connected(stream) + self.reserved[stream.id]

    def _check_room(self, stream: Stream, holding: Reservation | None = None) -> None:
        limit = self.config.max_viewers_per_stream
        n = self.count(stream) - (1 if holding is not None and holding.active else 0)
        if n >= limit:
            self._log(logging.WARNING, f"full:{stream.id}", "viewer refused: full", {"stream": stream.id, "max": limit})
            raise ViewerRefused("full", f"stream {stream.id} has its maximum of {limit} viewers "
                                        "(connected or connecting): try again later")

    def _check_session_room(self, stream: Stream, sid: str, client: str, holding: Reservation | None = None) -> None:
        """Room for one more viewer of the playback session ``sid``: the places of all
        sessions (``session_places``), then those of the sessions its client opened."""
        reg = sessions_of(stream)
        cfg = self.config
        held = 1 if holding is not None and holding.active and holding.session else 0
        used = reg.viewer_count() + self.reserved_sessions[stream.id] - held
        if used >= cfg.session_places:
            self._log(logging.WARNING, f"session-places:{stream.id}", "viewer refused: session places full",
                      {"stream": stream.id, "places": cfg.session_places})
            raise ViewerRefused("full", f"playback sessions full ({cfg.session_places} places, "
                                        f"{cfg.shared_reserved_places} kept for the shared playback): try again later "
                                        f"(stream {stream.id})")
        existing = reg.get(sid)
        owner = existing.client if existing is not None else client
        if reg.viewers_from(owner) >= cfg.max_sessions_per_client:
            self._log(logging.WARNING, f"client-sessions:{owner}", "viewer refused: client's sessions",
                      {"stream": stream.id, "client": owner, "max": cfg.max_sessions_per_client})
            raise ViewerRefused("client_limit", client_limit_message(owner, cfg.max_sessions_per_client, stream.id))

    def reserve(self, stream: Stream, session: str | None = None, client: str = "?") -> Reservation:
        """Hold a place for a viewer still connecting (of the playback session ``session``,
        if given); raises ViewerRefused ("full", "client_limit", "bad_session").
        Synchronous: nothing can take the place between the check and the hold."""
        self._check_room(stream)
        with_session = session is not None and sessions_of(stream) is not None
        if with_session:
            self._check_session_room(stream, _checked_id(session), client)
        return Reservation(self, stream.id, session=with_session)

    def first_frame_served(self, stream_id: str) -> None:
        if stream_id not in self.first_served:
            secs = round(time.monotonic() - self.started_at, 3)
            self.first_served[stream_id] = secs
            log.info("first frame served", extra={"kv": {"stream": stream_id, "since_startup_s": secs}})

    # ---- opening ----------------------------------------------------------------------------
    @contextlib.asynccontextmanager
    async def open_viewer(self, stream: Stream, *, transport: str, codec: str | None = None,
                          decoded: bool = False, session: str | None = None, client: str = "?",
                          maxsize: int | None = None, reservation: Reservation | None = None,
                          rung: str | int | None = None) -> AsyncIterator[Viewing]:
        """Subscribe a viewer to ``stream`` (see the module docstring); raises ViewerRefused."""
        try:
            codec = None if decoded else (codec or None)  # server decoding reads the primary
            try:
                stream.require_rendition(codec)
            except NoRendition as e:
                raise ViewerRefused("no_rendition", str(e)) from None
            if decoded and self.hub.decoders is None:
                raise ViewerRefused("no_decoder", "server-side decoding is not available on this server")
            self._check_room(stream, reservation)
            psession = self._open_session(stream, session, decoded, client, reservation)
        finally:
            if reservation is not None:
                reservation.release()  # from here on the viewer counts itself (or was refused)
        viewer = None
        try:
            source = psession.stream if psession is not None else stream
            rendition = source.rendition(codec)
            if rendition is None:  # (a session's player failed to open a rendition's file)
                raise ViewerRefused("no_rendition", f"stream {stream.id}: this playback session has no "
                                                    f"{str(codec)[:20]} rendition")
            maxsize = maxsize or self.config.queue_frames
            if decoded:
                viewer = await subscribe_decoded(self.hub, source, maxsize=maxsize, transport=transport)
                if psession is not None:
                    psession.decoded_viewers += 1
            else:
                budget = self.config.latency_budget_ms / 1e3 or None
                controller = self._controller(rendition, rung, budget)
                viewer = rendition.subscribe(transport=transport, maxsize=maxsize, budget_s=budget, controller=controller)
            yield Viewing(viewer, stream, rendition, psession, self)
        finally:
            if viewer is not None:
                viewer.stream.unsubscribe(viewer)  # (a decoded fan-out stops its decoder after the last)
                if decoded and psession is not None:
                    psession.decoded_viewers -= 1
            if psession is not None:
                sessions_of(stream).release(psession)

    @staticmethod
    def check_rung(rendition: Stream, rung: str | int | None) -> int | None:
        """``?rung=`` as a rung index of ``rendition`` (None: not pinned); raises
        ViewerRefused("no_rung") naming the rungs there are."""
        if rung is None or rung == "":
            return None
        n = rendition.n_rungs
        try:
            pinned = int(rung)
        except (TypeError, ValueError):
            pinned = -1
        if not 0 <= pinned < n:
            have = f"rungs 0..{n - 1}" if n > 1 else "one rung, 0 (no bitrate ladder)"
            raise ViewerRefused("no_rung", f"stream {rendition.id} has no rung {str(rung)[:12]} (it has {have})")
        return pinned

    def _controller(self, rendition: Stream, rung: str | int | None, budget: float | None) -> RungController | None:
        """A rung controller for a viewer of a ladder stream (None for a single rung)."""
        pinned = self.check_rung(rendition, rung)
        n = rendition.n_rungs
        if n == 1:
            return None
        return RungController(n, rendition.rung_rates_bps, budget_s=budget or 0.3, fps=float(rendition.header.fps),
                              pinned=pinned)

    def _open_session(self, stream: Stream, session: str | None, decoded: bool, client: str,
                      holding: Reservation | None) -> PlaybackSession | None:
        if session is None or sessions_of(stream) is None:
            return None
        if decoded and self.hub.private_decoders() >= MAX_DECODED_SESSIONS:
            log.info("decoded viewer watches the shared playback (decoded sessions full)",
                     extra={"kv": {"stream": stream.id}})
            return None
        self._check_session_room(stream, _checked_id(session), client, holding)
        try:
            return open_session(stream, session, client)
        except SessionError as e:
            raise ViewerRefused(e.reason, str(e)) from None


def _checked_id(sid: str) -> str:
    try:
        return check_session_id(sid)
    except SessionError as e:
        raise ViewerRefused("bad_session", str(e)) from None
