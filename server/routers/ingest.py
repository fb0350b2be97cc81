"""Producer WebSocket: ``/ingest/{stream}`` (docs/SERVER.md).

Authentication: ``Authorization: Bearer <token>`` on the upgrade request, compared in
constant time with the server's ingest token. Header only (no ``?token=`` query: URLs end
up in logs and browser history; browsers cannot set this header, and producers are not
browsers). Wrong or missing token: the connection is closed with 1008 and a reason before
any data is read.

Protocol: binary messages, one record per message. The first record must be a stream
header, then frame records. Every message is parsed with ``parse_record`` (limit: the
server's max record size). A bad record -- malformed, checksum mismatch, a declared length
over the limit, a frame before any header, a non-increasing frame index, the wrong number
of views, a server-decoded record, a text message -- is skipped, and the producer gets a
JSON text message ``{"error": "...", "kind": "MalformedRecord", "frame": 12}`` (``frame`` is
null when unknown). Viewers never see it. A message over the WebSocket size limit (max record
size + 16 bytes of envelope) closes the connection with 1009.

Reconnects: when the producer disconnects the stream stays and its viewers stay connected.
A producer reconnecting with the same header continues the stream (frame numbers may start
over; viewers resume at the next keyframe); with a different header the viewers receive the
new header. ``?record=1`` (or the server's ``--record``) records the session into
``DATA/recordings/``.

Renditions (docs/FORMAT.md 6.1): ``/ingest/NAME?codec=vp9`` carries the vp9 rendition of
stream NAME, one connection per rendition, each header in its own codec (another codec is
refused). The first rendition to arrive creates the stream (its primary); the others
become its alternates. Each rendition's producer comes and goes on its own. Only the
primary is recorded.

Close codes: 1008 bad/missing token or origin, or ingest disabled; 1009 message too big;
4400 invalid stream name; 4408 nothing received for ``ingest_idle_timeout_s`` (default 10 s);
4409 the stream is served by the server itself (demo/recording) or another producer is connected
(to the same rendition).
"""
from __future__ import annotations

import asyncio
import json
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from viewer_py.format.records import (AudioRecord, FrameRecord, LadderRecord, RecordError, StreamHeader, parse_record,
                                     peek)

from ..config import ServerConfig, origin_allowed, valid_name
from ..deps import StateDep
from ..hub import Hub, OutOfOrderRecord, Stream
from ..serving import bearer, ingest_authorized
from ..sources import StreamRecorder
from .closing import CLOSE_BAD_NAME, CLOSE_CONFLICT, CLOSE_IDLE, CLOSE_POLICY, CLOSE_TOO_BIG, refuse, truthy

log = logging.getLogger("tele360.server")
router = APIRouter()


@router.websocket("/ingest/{stream_id}")
async def ingest(ws: WebSocket, stream_id: str, state: StateDep, codec: str | None = None, record: str | None = None):
    cfg, hub, sources, producers, recorders = state.config, state.hub, state.sources, state.producers, state.recorders
    if not valid_name(stream_id):
        return await refuse(ws, CLOSE_BAD_NAME, "invalid stream name: use 1-64 characters of A-Z a-z 0-9 _ -")
    if not cfg.ingest_enabled:
        return await refuse(ws, CLOSE_POLICY, "ingest is disabled on this server (start it with --ingest-token or TELE360_INGEST_TOKEN)")
    if not origin_allowed(ws.headers.get("origin"), ws.headers.get("host"), cfg):
        return await refuse(ws, CLOSE_POLICY, f"origin {ws.headers.get('origin')} is not allowed")
    presented = bearer(ws.headers.get("authorization"))
    if not ingest_authorized(cfg, presented):
        why = "missing ingest token (send 'Authorization: Bearer TOKEN')" if presented is None else "wrong ingest token"
        log.warning("producer refused", extra={"kv": {"stream": stream_id, "reason": why,
                                                      "client": ws.client.host if ws.client else "?"}})
        return await refuse(ws, CLOSE_POLICY, why)
    existing = hub.get(stream_id)
    if existing is not None and existing.source != "ingest":
        return await refuse(ws, CLOSE_CONFLICT, f"stream {stream_id} is a {existing.source} stream of this server; choose another name")
    if stream_id in sources:
        return await refuse(ws, CLOSE_CONFLICT, f"stream {stream_id} is reserved for a server source; choose another name")
    codec = codec or None
    producer_key = stream_id if codec is None else f"{stream_id}?codec={codec}"
    # a producer without ?codec= feeds the primary, so it conflicts with ?codec=PRIMARY's
    primary = existing.header.codec if existing is not None else None
    same = {producer_key, stream_id if codec == primary else producer_key,
            f"{stream_id}?codec={primary}" if codec is None and primary else producer_key}
    if any(k in producers for k in same):
        return await refuse(ws, CLOSE_CONFLICT, f"another producer is connected to stream {stream_id}"
                                                + (f" (rendition {codec[:20]})" if codec else ""))
    # Claim the rendition before the first await: two producers racing through accept()
    # would otherwise both pass the check above.
    recording = cfg.record or truthy(record)
    client = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
    session = {"client": client, "records": 0, "refused": 0, "record": recording}
    producers[producer_key] = session
    try:
        await ws.accept()
    except BaseException:
        _release(producers, producer_key, session)
        raise
    log.info("producer connected", extra={"kv": {"stream": stream_id, "client": client, "record": recording}})
    stream: Stream | None = None
    recorder: StreamRecorder | None = None
    limit = cfg.max_record_bytes

    async def refuse_record(e: Exception, frame: int | None) -> None:
        session["refused"] += 1
        log.warning("record refused", extra={"kv": {"stream": stream_id, "frame": frame, "kind": type(e).__name__, "error": str(e)}})
        await ws.send_text(json.dumps({"error": str(e), "kind": type(e).__name__, "frame": frame}))

    try:
        while True:
            try:
                msg = await asyncio.wait_for(ws.receive(), cfg.ingest_idle_timeout_s)
            except asyncio.TimeoutError:
                # A frozen producer (stopped, socket open) must not hold the stream name.
                log.warning("producer idle: disconnecting", extra={"kv": {"stream": stream_id, "idle_s": cfg.ingest_idle_timeout_s}})
                await ws.close(code=CLOSE_IDLE, reason=f"no record for {cfg.ingest_idle_timeout_s:g} s: disconnected")
                break
            if msg["type"] == "websocket.disconnect":
                break
            data = msg.get("bytes")
            if data is None:
                await refuse_record(ValueError("text messages are not records: send binary messages, one record each"), None)
                continue
            if len(data) > cfg.ws_max_message_bytes:  # the server's WS limit normally closes first
                await ws.close(code=CLOSE_TOO_BIG, reason=f"message of {len(data)} bytes exceeds {cfg.ws_max_message_bytes}")
                break
            try:
                rec, used = parse_record(data, limit)
                if used != len(data):
                    raise RecordError(f"message holds {len(data) - used} bytes after the record: send one record per message")
            except RecordError as e:
                await refuse_record(e, None)
                continue
            if isinstance(rec, StreamHeader):
                if codec is not None and rec.codec != codec:
                    await refuse_record(ValueError(f"this connection carries the {codec} rendition "
                                                   f"(?codec={codec}) but the header is {rec.codec}"), None)
                    continue
                stream = _on_header(hub, cfg, stream_id, rec, stream, codec)
                if recording and recorder is None and hub.get(stream_id) is stream:
                    recorder = StreamRecorder(stream, cfg.recordings_dir, limit)
                    recorders.add(recorder)
                continue
            if isinstance(rec, AudioRecord):
                if stream is None:
                    await refuse_record(ValueError("the first record must be a stream header"), rec.packet_index)
                    continue
                stream.publish_audio(data, peek(data))
                session["records"] += 1
                continue
            if not isinstance(rec, (FrameRecord, LadderRecord)):
                await refuse_record(ValueError("producers send frame (or ladder) records, not server-decoded records"),
                                    rec.frame_index)
                continue
            if stream is None:
                await refuse_record(ValueError("the first record must be a stream header"), rec.frame_index)
                continue
            try:
                stream.publish(data, rec)
                session["records"] += 1
            except (OutOfOrderRecord, ValueError) as e:
                await refuse_record(e, rec.frame_index)
    except WebSocketDisconnect:
        pass
    except (RuntimeError, OSError) as e:  # send on a closing connection
        log.info("producer connection error", extra={"kv": {"stream": stream_id, "error": str(e)}})
    finally:
        _release(producers, producer_key, session)
        if stream is not None:
            stream.producer_gone()  # frees the GOP cache; the stream expires if nobody resumes it
        if recorder is not None:
            recorder.close()
            recorders.discard(recorder)
        log.info("producer disconnected", extra={"kv": {"stream": stream_id, "records": session["records"],
                                                        "refused": session["refused"]}})


def _release(producers: dict, producer_key: str, session: dict) -> None:
    """Free exactly the producer key this connection claimed (not a successor's)."""
    if producers.get(producer_key) is session:
        del producers[producer_key]


def _on_header(hub: Hub, cfg: ServerConfig, stream_id: str, header: StreamHeader, current: Stream | None,
               codec: str | None = None) -> Stream:
    stream = hub.get(stream_id)
    if stream is not None and codec is not None and stream.rendition(codec) is None:
        alt = stream.alternates[codec] = Stream(stream_id, header, "ingest", cfg.queue_frames,
                                                gop_max_frames=cfg.gop_frames_limit, gop_max_bytes=cfg.gop_cache_bytes)
        log.info("rendition added", extra={"kv": {"stream": stream_id, "codec": codec}})
        alt.producer_back()
        return alt
    if stream is not None and codec is not None:
        stream = stream.rendition(codec)
    if stream is None:
        stream = hub.add(Stream(stream_id, header, "ingest", cfg.queue_frames, gop_max_frames=cfg.gop_frames_limit,
                                gop_max_bytes=cfg.gop_cache_bytes))
        log.info("stream created", extra={"kv": {"stream": stream_id, "codec": header.codec, "views": header.views,
                                                 "tile": f"{header.tile_width}x{header.tile_height}", "fps": header.fps}})
    elif header.to_json() == stream.header.to_json():
        stream.restart_sequence()  # same stream continues; frame numbers may start over
        if current is None:
            log.info("producer resumed stream", extra={"kv": {"stream": stream_id}})
    else:
        stream.set_header(header)  # viewers get the new header and resync at a keyframe
        log.info("stream header changed", extra={"kv": {"stream": stream_id, "codec": header.codec, "views": header.views,
                                                        "tile": f"{header.tile_width}x{header.tile_height}"}})
    stream.producer_back()
    return stream
