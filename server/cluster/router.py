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
    try:
        streams = await link.entries(link.kv_streams)
        edges = await link.entries(link.kv_edges)
    except Exception as e:  # noqa: BLE001 - NATS reconnecting
        raise HTTPException(503, f"NATS key-value buckets unavailable: {type(e).__name__}: {e}") from e
    return {"self": role.stats(), "streams": streams, "edges": edges,
            "total_viewers": sum(int(e.get("total_viewers", 0)) for e in edges.values())}
