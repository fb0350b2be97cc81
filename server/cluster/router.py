"""``GET /api/cluster``: this server's role and NATS link, the cluster's streams and every
edge's viewer counts (from the key-value buckets, docs/SCALING.md)."""
from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field

from ..deps import ClusterDep

router = APIRouter()


class ClusterInfo(BaseModel):
    model_config = {"extra": "allow"}
    self_: dict = Field(alias="self", description="this server's role, NATS link and streams (its stats())")
    streams: dict[str, dict] = Field(description="the cluster's streams (key-value bucket), by id")
    edges: dict[str, dict] = Field(description="every edge's viewer counts (key-value bucket), by edge id")
    total_viewers: int | None = Field(description="viewers on every edge (null when the buckets cannot be read)")
    kv_error: str | None = Field(None, description="why the buckets could not be read (NATS reconnecting...)")


@router.get("/api/cluster", tags=["cluster"], response_model=ClusterInfo, response_model_exclude_unset=True,
            response_model_by_alias=True,
            responses={503: {"description": "this server is not connected to a NATS cluster yet"}})
async def cluster(role: ClusterDep):
    if role is None:
        raise HTTPException(503, "this server is not connected to a NATS cluster yet")
    link = role.link
    out = {"self": role.stats(), "streams": {}, "edges": {}, "total_viewers": None}
    try:
        out["streams"] = await link.entries(link.kv_streams)
        out["edges"] = await link.entries(link.kv_edges)
        out["total_viewers"] = sum(int(e.get("total_viewers", 0)) for e in out["edges"].values())
    except Exception as e:  # noqa: BLE001 - NATS reconnecting, or JetStream electing a leader
        out["kv_error"] = f"{type(e).__name__}: {e}"
    return out
