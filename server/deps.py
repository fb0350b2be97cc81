"""Typed FastAPI dependencies: what a route needs from the app, declared in its signature
instead of dug out of ``request.app.state``.

    @router.get("/api/streams/{stream_id}")
    async def get_stream(stream_id: str, hub: HubDep, cfg: ConfigDep): ...
"""
from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from .config import ServerConfig
from .hub import Hub


def get_config(request: Request) -> ServerConfig:
    return request.app.state.config


def get_hub(request: Request) -> Hub:
    return request.app.state.hub


def get_sources(request: Request) -> dict:
    """{stream id: Source} of the server-produced streams (demo, recordings)."""
    return request.app.state.sources


ConfigDep = Annotated[ServerConfig, Depends(get_config)]
HubDep = Annotated[Hub, Depends(get_hub)]
SourcesDep = Annotated[dict, Depends(get_sources)]
