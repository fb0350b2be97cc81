"""``GET /api/cluster``: this server's role and NATS link, the cluster's streams and every
edge's viewer counts (from the key-value buckets, docs/SCALING.md)."""
from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request

router = APIRouter()


@router.get("/api/cluster", tags=["cluster"])
async def cluster(request: Request):
    role = getattr(request.app.state, "cluster", None)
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
