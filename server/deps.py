"""Typed FastAPI dependencies: what a route needs from the app, declared in its signature
instead of dug out of ``request.app.state``.

    @router.get("/api/streams/{stream_id}")
    async def get_stream(stream_id: str, hub: HubDep, cfg: ConfigDep): ...
"""
from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection  # a Request or a WebSocket

from .config import ServerConfig
from .hub import Hub


def get_config(conn: HTTPConnection) -> ServerConfig:
    return conn.app.state.config


def get_hub(conn: HTTPConnection) -> Hub:
    return conn.app.state.hub


def get_sources(conn: HTTPConnection) -> dict:
    """{stream id: Source} of the server-produced streams (demo, recordings)."""
    return conn.app.state.sources


ConfigDep = Annotated[ServerConfig, Depends(get_config)]
HubDep = Annotated[Hub, Depends(get_hub)]
SourcesDep = Annotated[dict, Depends(get_sources)]
