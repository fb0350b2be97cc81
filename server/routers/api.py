"""JSON API (also listed at /docs): streams, their statistics, playback control,
recordings, health."""
from __future__ import annotations

import logging
import time
from typing import Literal

from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel, Field

from ..config import NAME_RE, valid_name
from ..sources import RecordingSource, list_recordings, recording_path
from .ws import viewer_count

log = logging.getLogger("tele360.server")
router = APIRouter()


class Control(BaseModel):
    action: Literal["play", "pause", "step", "seek"]
    frame: int | None = Field(None, description="frame index to show (seek only); the player restarts "
                                                "from the keyframe at or before it")


def _check_name(name: str, what: str = "stream") -> None:
    if not valid_name(name):
        raise HTTPException(400, f"invalid {what} name {name!r}: must match {NAME_RE.pattern}")


def rendition_info(h, stream_id: str) -> dict:
    """What a viewer needs to pick a rendition it can decode (docs/SERVER.md "Renditions")."""
    return {"codec": h.codec, "codec_strings": h.codec_strings, "msb_pix_fmt": h.msb_pix_fmt,
            "lsb_pix_fmt": h.lsb_pix_fmt, "views": h.views, "tile_width": h.tile_width,
            "tile_height": h.tile_height, "ws_url": f"/ws/{stream_id}?codec={h.codec}"}


def describe_stream(app, stream) -> dict:
    h = stream.header
    d = {
        "id": stream.id, "source": stream.source, "profile": h.profile, "codec": h.codec, "fps": h.fps,
        "views": h.views, "tile_width": h.tile_width, "tile_height": h.tile_height, "gop": h.gop,
        "codec_strings": h.codec_strings, "viewers": viewer_count(app, stream),
        "producer_connected": stream.producer_connected, "last_frame_index": stream.last_frame_index,
        "view_url": f"/view/{stream.id}", "ws_url": f"/ws/{stream.id}",
        "renditions": [rendition_info(r.header, stream.id) for r in stream.renditions],
    }
    if stream.controls is not None:
        st = stream.controls.state()
        d["frame_count"] = st["frame_count"]
        d["playback"] = st
    src = app.state.sources.get(stream.id)
    if src is not None:
        d["startup"] = src.describe()
    return d


@router.get("/healthz", tags=["server"])
async def healthz(request: Request):
    app = request.app
    return {"ok": True, "uptime_s": round(time.monotonic() - app.state.started_at, 3),
            "streams": len(app.state.hub.streams),
            "sources": {sid: s.state for sid, s in app.state.sources.items()}}


@router.get("/api/streams", tags=["streams"])
async def list_streams(request: Request):
    """Every stream: live ones and server sources still being prepared (``state``)."""
    app = request.app
    out = [describe_stream(app, s) for s in app.state.hub.streams.values()]
    for sid, src in app.state.sources.items():
        if app.state.hub.get(sid) is None:
            out.append({"id": sid, "source": src.kind, "state": src.state, "startup": src.describe(),
                        "view_url": f"/view/{sid}", "ws_url": f"/ws/{sid}",
                        "renditions": [rendition_info(h, sid) for h in getattr(src, "planned_headers", [])]})
    return out


def _stream_or_404(request: Request, stream_id: str):
    _check_name(stream_id)
    s = request.app.state.hub.get(stream_id)
    if s is None:
        src = request.app.state.sources.get(stream_id)
        if src is not None:
            raise HTTPException(503, f"stream {stream_id} is not ready yet ({src.state}, {src.progress:.0%})")
        raise HTTPException(404, f"no stream named {stream_id}")
    return s


@router.get("/api/streams/{stream_id}", tags=["streams"])
async def get_stream(request: Request, stream_id: str):
    return describe_stream(request.app, _stream_or_404(request, stream_id))


@router.get("/api/streams/{stream_id}/stats", tags=["streams"])
async def stream_stats(request: Request, stream_id: str):
    """The hub's statistics: ingest rate, bitrate, per-viewer queue depth / drops / sent,
    server-added latency (ingest to WebSocket send returned) p50/p99 in ms."""
    s = _stream_or_404(request, stream_id)
    st = s.stats()
    if s.alternates:  # the other renditions' own figures (their viewers, bitrate)
        st["renditions"] = {c: alt.stats() for c, alt in s.alternates.items()}
    reg = getattr(request.app.state.hub, "server_decoders", None)
    if reg is not None and stream_id in reg.decoders:
        st["server_decoder"] = reg.decoders[stream_id].stats()
    if s.controls is not None:
        st["playback"] = s.controls.state()
    src = request.app.state.sources.get(stream_id)
    if src is not None:
        st["startup"] = src.describe()
    if stream_id in request.app.state.first_served:
        st["first_frame_served_s"] = request.app.state.first_served[stream_id]
    prod = request.app.state.producers.get(stream_id)
    if prod is not None:
        st["producer"] = dict(prod)
    return st


@router.get("/api/streams/{stream_id}/control", tags=["playback"])
async def get_control(request: Request, stream_id: str):
    s = _stream_or_404(request, stream_id)
    if s.controls is None:
        raise HTTPException(409, f"stream {stream_id} is live ({s.source}): it has no playback controls")
    return s.controls.state()


@router.post("/api/streams/{stream_id}/control", tags=["playback"])
async def control(request: Request, stream_id: str, body: Control):
    """Playback of a recording-backed stream (also the demo): play, pause, step one frame
    (pauses), seek to a frame index. Returns the playback state, including ``frame_index``
    (the frame last sent)."""
    s = _stream_or_404(request, stream_id)
    if s.controls is None:
        raise HTTPException(409, f"stream {stream_id} is live ({s.source}): it has no playback controls")
    try:
        state = s.controls.control(body.action, body.frame)
    except ValueError as e:
        raise HTTPException(400, str(e)) from e
    log.info("playback control", extra={"kv": {"stream": stream_id, "action": body.action, "frame": body.frame,
                                               "state": state["state"], "frame_index": state["frame_index"]}})
    return state


@router.get("/api/recordings", tags=["recordings"])
async def recordings(request: Request):
    """Recording files in DATA/recordings (live streams recorded with ?record=1 / --record)."""
    return list_recordings(request.app.state.config.recordings_dir)


@router.post("/api/recordings/{name}/open", tags=["recordings"])
async def open_recording(request: Request, name: str, paused: bool = False):
    """Serve DATA/recordings/NAME.t360 as the stream NAME (looping like --recording)."""
    _check_name(name, "recording")
    app = request.app
    path = recording_path(app.state.config.recordings_dir, name)
    if not path.is_file():
        raise HTTPException(404, f"no recording named {name}")
    if app.state.hub.get(name) is not None or name in app.state.sources:
        raise HTTPException(409, f"a stream named {name} already exists")
    src = RecordingSource(name, path, app.state.config, start_paused=paused)
    try:
        await src.start(app.state.hub)
    except Exception as e:  # noqa: BLE001
        raise HTTPException(422, f"recording {name} cannot be played: {e}") from e
    app.state.sources[name] = src
    return describe_stream(app, src.player.stream)


@router.get("/api/server", tags=["server"])
async def server_info(request: Request):
    """Public settings a client may need (limits), never the token."""
    cfg = request.app.state.config
    return {"max_record_bytes": cfg.max_record_bytes, "ws_max_message_bytes": cfg.ws_max_message_bytes,
            "max_viewers_per_stream": cfg.max_viewers_per_stream, "queue_frames": cfg.queue_frames,
            "ingest_enabled": cfg.ingest_enabled, "stream_name_pattern": NAME_RE.pattern}
