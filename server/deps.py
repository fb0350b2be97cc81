"""Typed FastAPI dependencies: what a route needs from the app, declared in its signature
instead of dug out of ``request.app.state``. They work in HTTP and WebSocket routes alike
(``HTTPConnection`` is either). They are ``async def`` so FastAPI calls them in place
rather than through its thread pool (a thread hop per dependency per request).

    @router.get("/api/streams/{stream_id}")
    async def get_stream(stream_id: str, hub: HubDep, cfg: ConfigDep): ...

What ``app.state`` holds is set up in server/app.py (``create_app``); server/cluster reads
the same attributes, so they stay where they are and these only name them.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends
from starlette.requests import HTTPConnection  # a Request or a WebSocket

from .config import ServerConfig
from .hub import Hub
from .limits import KeyedBuckets

if TYPE_CHECKING:  # (the WebRTC router imports aiortc: only when it is used)
    from .routers.webrtc import WebRTCManager


async def get_config(conn: HTTPConnection) -> ServerConfig:
    return conn.app.state.config


async def get_hub(conn: HTTPConnection) -> Hub:
    return conn.app.state.hub


async def get_sources(conn: HTTPConnection) -> dict:
    """{stream id: Source} of the server-produced streams (demo, recordings)."""
    return conn.app.state.sources


async def get_producers(conn: HTTPConnection) -> dict[str, dict]:
    """{producer key (stream id, or ``ID?codec=C`` for a rendition): its description} of the
    connected ingest producers (server/routers/ingest.py)."""
    return conn.app.state.producers


async def get_recorders(conn: HTTPConnection) -> set:
    """The StreamRecorders of ``?record=1`` producers (closed at shutdown)."""
    return conn.app.state.recorders


async def get_first_served(conn: HTTPConnection) -> dict[str, float]:
    """{stream id: seconds from startup to its first frame sent} (written by /ws)."""
    return conn.app.state.first_served


async def get_started_at(conn: HTTPConnection) -> float:
    """``time.monotonic()`` at startup."""
    return conn.app.state.started_at


async def get_control_limits(conn: HTTPConnection) -> KeyedBuckets:
    """Rate limits of shared playback control, per stream."""
    return conn.app.state.control_limits


async def get_webrtc(conn: HTTPConnection) -> "WebRTCManager | None":
    """The WebRTC peer connections (server/routers/webrtc.py; None in an app without that
    router): its pending offers count toward ``--max-viewers`` beside the hub's viewers."""
    return getattr(conn.app.state, "webrtc", None)


async def get_plugins(conn: HTTPConnection) -> dict[str, bool]:
    """Which optional routers work on this server: {"webrtc": ..., "server_decode": ...}."""
    return conn.app.state.plugins


async def get_cluster(conn: HTTPConnection) -> Any:
    """This server's cluster role (server/cluster: an Origin or an Edge), None outside a
    NATS cluster or before it connected."""
    return getattr(conn.app.state, "cluster", None)


ConfigDep = Annotated[ServerConfig, Depends(get_config)]
HubDep = Annotated[Hub, Depends(get_hub)]
SourcesDep = Annotated[dict, Depends(get_sources)]
ProducersDep = Annotated[dict, Depends(get_producers)]
RecordersDep = Annotated[set, Depends(get_recorders)]
FirstServedDep = Annotated[dict, Depends(get_first_served)]
StartedAtDep = Annotated[float, Depends(get_started_at)]
ControlLimitsDep = Annotated[KeyedBuckets, Depends(get_control_limits)]
WebRTCDep = Annotated[Any, Depends(get_webrtc)]  # WebRTCManager | None
PluginsDep = Annotated[dict, Depends(get_plugins)]
ClusterDep = Annotated[Any, Depends(get_cluster)]  # Origin | Edge | None
