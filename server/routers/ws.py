"""Viewer WebSocket: ``/ws/{stream}`` (docs/SERVER.md).

The server sends binary messages, one record per message: the stream header record, then
frame records (from the latest keyframe on: a late joiner starts at once), and a new header
whenever the producer changes it. With ``?decoded=1`` the records are server-decoded records
(docs/FORMAT.md 5.1) from ``server/server_decode.py``, after a header with
``extra.delivery = "decoded"``. With ``?codec=vp9`` (any codec the stream has a rendition in,
docs/FORMAT.md 6.1) the records are those of that rendition; without it, the primary's.

The send loop reads the viewer's own bounded hub queue: a slow viewer only fills its own
queue, which the hub empties on overflow (skipping to the next keyframe); nothing here ever
blocks the hub or the producer. Messages from the viewer are read and ignored (they only
keep the connection's state current); one over ``viewer_max_message_bytes`` (4 KiB) closes
the connection with 1009 before it is buffered (server/serving.py).

``?session=ID`` on a recording-backed stream: the viewer watches its own playback cursor
(server/playback.py), controlled at ``/api/streams/{stream}/sessions/ID/control``.

Close codes (always after the upgrade, with a reason a person can read):
    1001  server shutting down / stream removed
    1008  origin not allowed
    1009  a message over the viewer limit (4 KiB)
    1013  too many viewers on this stream, try again later
    4400  invalid stream name (must match [A-Za-z0-9_-]{1,64})
    4404  no such stream
    4406  the stream has no rendition in the ?codec= asked for (reason lists those it has)
    4415  server-side decoding (?decoded=1) is not available on this server
    4500  the stream's source failed (reason says why)
"""
from __future__ import annotations

import asyncio
import logging
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from ..config import origin_allowed, valid_name
from ..deps import ConfigDep, FirstServedDep, HubDep, SourcesDep, StartedAtDep, WebRTCDep
from ..hub import NoRendition
from ..playback import MAX_DECODED_SESSIONS, SessionError, decoded_sessions, open_session, sessions_of
from ..sources import find_stream

log = logging.getLogger("tele360.server")
router = APIRouter()

CLOSE_GOING_AWAY = 1001
CLOSE_POLICY = 1008
CLOSE_TRY_AGAIN = 1013
CLOSE_BAD_NAME = 4400
CLOSE_NO_STREAM = 4404
CLOSE_NO_RENDITION = 4406
CLOSE_NO_DECODER = 4415
CLOSE_SOURCE_FAILED = 4500


def truthy(v: str | None) -> bool:
    return (v or "").lower() in ("1", "true", "yes", "on")


async def refuse(ws: WebSocket, code: int, reason: str) -> None:
    """Close with a code and a reason, accepting the upgrade first if needed (a refused
    handshake would reach the browser as a bare 403 without either)."""
    from starlette.websockets import WebSocketState

    try:
        if ws.client_state == WebSocketState.CONNECTING:
            await ws.accept()
        await ws.close(code=code, reason=reason[:120])  # close reasons are limited to 123 bytes
    except (RuntimeError, OSError, WebSocketDisconnect):
        pass  # the client is already gone


def connected_viewers(hub, stream) -> int:
    """Viewers of ``stream`` on every transport: the hub viewers of all its renditions, its
    server-decoded viewers and the viewers of its per-viewer playback cursors
    (server/playback.py)."""
    n = sum(len(r.viewers) for r in stream.renditions)
    reg = getattr(hub, "server_decoders", None)
    if reg is not None:
        d = reg.decoders.get(stream.id)
        if d is not None and d.source is stream:
            n += len(d.fanout.viewers)
    sessions = getattr(stream.controls, "sessions", None)
    if sessions is not None:
        n += sessions.viewer_count()
    return n


def viewer_count(hub, stream, webrtc=None) -> int:
    """What ``--max-viewers`` limits: connected viewers plus WebRTC offers waiting for their
    data channel (each holds sockets and a reserved place; ``webrtc``: the WebRTCManager,
    None before the first offer)."""
    n = connected_viewers(hub, stream)
    if webrtc is not None:
        n += webrtc.pending(stream.id)
    return n


def load_server_decode():
    try:
        from .. import server_decode
    except ModuleNotFoundError as e:
        if e.name not in ("server.server_decode",):
            log.warning("server_decode failed to import", extra={"kv": {"error": str(e)}})
        return None
    except ImportError as e:
        log.warning("server_decode failed to import", extra={"kv": {"error": str(e)}})
        return None
    return server_decode if hasattr(server_decode, "subscribe_decoded") else None


@router.websocket("/ws/{stream_id}")
async def view_stream(ws: WebSocket, stream_id: str, cfg: ConfigDep, hub: HubDep, sources: SourcesDep,
                      webrtc: WebRTCDep, first_served: FirstServedDep, started_at: StartedAtDep,
                      codec: str | None = None, decoded: str | None = None, session: str | None = None):
    if not valid_name(stream_id):
        return await refuse(ws, CLOSE_BAD_NAME, "invalid stream name: use 1-64 characters of A-Z a-z 0-9 _ -")
    origin = ws.headers.get("origin")
    if not origin_allowed(origin, ws.headers.get("host"), cfg):
        log.warning("viewer refused: origin", extra={"kv": {"stream": stream_id, "origin": origin}})
        return await refuse(ws, CLOSE_POLICY, f"origin {origin} is not allowed (start the server with --allowed-origin {origin})")
    # Accept now: a viewer of a demo that is still encoding waits on an open connection.
    await ws.accept()
    decoded = truthy(decoded)
    sd = None
    if decoded:
        sd = load_server_decode()
        if sd is None:
            return await refuse(ws, CLOSE_NO_DECODER, "server-side decoding is not available on this server")
    stream = await find_stream(hub, sources, stream_id)
    if stream is None:
        src = sources.get(stream_id)
        if src is not None and src.state == "failed":
            return await refuse(ws, CLOSE_SOURCE_FAILED, f"stream {stream_id} failed to start: {src.error}")
        return await refuse(ws, CLOSE_NO_STREAM, f"no stream named {stream_id}")
    codec = codec or None
    if decoded:
        codec = None  # server decoding reads the primary, whatever was asked
    try:
        stream.require_rendition(codec)
    except NoRendition as e:
        return await refuse(ws, CLOSE_NO_RENDITION, str(e))
    if viewer_count(hub, stream, webrtc) >= cfg.max_viewers_per_stream:
        log.warning("viewer refused: full", extra={"kv": {"stream": stream_id, "max": cfg.max_viewers_per_stream}})
        return await refuse(ws, CLOSE_TRY_AGAIN,
                            f"stream {stream_id} has its maximum of {cfg.max_viewers_per_stream} viewers: try again later")
    # ?session=ID on a recording-backed stream: this viewer's own playback cursor.
    psession = None
    if session is not None and stream.controls is not None:
        if decoded and decoded_sessions(hub) >= MAX_DECODED_SESSIONS:
            log.info("decoded viewer watches the shared playback (decoded sessions full)", extra={"kv": {"stream": stream_id}})
        else:
            try:
                psession = open_session(stream, session)
            except SessionError as e:
                return await refuse(ws, CLOSE_BAD_NAME if "invalid" in str(e) else CLOSE_TRY_AGAIN, str(e))
    source = psession.stream if psession is not None else stream
    # a session's cursor plays the same renditions as the shared playback (server/sources.py)
    rendition = source.rendition(codec)
    if rendition is None:  # (a session's player failed to open a rendition's file)
        sessions_of(stream).release(psession)
        return await refuse(ws, CLOSE_NO_RENDITION, f"stream {stream_id}: this playback session has no {codec[:20]} rendition")
    if decoded:
        try:
            viewer = await sd.subscribe_decoded(hub, source, maxsize=cfg.queue_frames, transport="ws")
        except KeyError:
            return await ws.close(code=CLOSE_NO_STREAM, reason=f"no stream named {stream_id}")
        unsubscribe = getattr(sd, "unsubscribe_decoded", None) or (lambda v: v.stream.unsubscribe(v))
        if psession is not None:
            psession.decoded_viewers += 1
    else:
        viewer = rendition.subscribe(transport="ws", maxsize=cfg.queue_frames)
        unsubscribe = rendition.unsubscribe
    client = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
    log.info("viewer connected", extra={"kv": {"stream": stream_id, "viewer": viewer.id, "client": client,
                                               "decoded": decoded, "codec": rendition.header.codec, "viewers": viewer_count(hub, stream, webrtc)}})

    async def drain_incoming():
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return
        except (WebSocketDisconnect, RuntimeError):
            return

    reader = asyncio.get_running_loop().create_task(drain_incoming())
    reason = "client left"
    try:
        while True:
            get = asyncio.ensure_future(viewer.get())
            done, _ = await asyncio.wait({get, reader}, return_when=asyncio.FIRST_COMPLETED)
            if reader in done:
                get.cancel()
                break
            try:
                item = get.result()
            except ConnectionAbortedError:
                reason = "stream closed"
                try:
                    await ws.close(code=CLOSE_GOING_AWAY, reason="stream closed (server shutting down or stream removed)")
                except RuntimeError:
                    pass
                break
            await ws.send_bytes(item.data)
            viewer.mark_sent(item)
            if item.kind == "frame" and stream_id not in first_served:
                secs = round(time.monotonic() - started_at, 3)
                first_served[stream_id] = secs
                log.info("first frame served", extra={"kv": {"stream": stream_id, "since_startup_s": secs}})
    except (WebSocketDisconnect, RuntimeError, OSError) as e:
        reason = f"send failed: {type(e).__name__}"
    finally:
        reader.cancel()
        unsubscribe(viewer)
        if psession is not None:
            if decoded:
                psession.decoded_viewers -= 1
            sessions_of(stream).release(psession)
        log.info("viewer left", extra={"kv": {"stream": stream_id, "viewer": viewer.id, "reason": reason,
                                              "sent": viewer.sent, "dropped": viewer.dropped}})
