"""The edge: serves the cluster's streams from NATS through the ordinary hub.

- The stream list comes from the ``t360_streams`` key-value bucket: every stream there is
  an :class:`EdgeStream` in this server's hub (so ``/api/streams``, the pages and
  ``/ws/{stream}`` work unchanged), fed from NATS only while it has viewers: its first
  viewer starts a :class:`Feed`, its last viewer leaving stops it (after ``LINGER_S``, so a
  page reload does not resubscribe).
- A :class:`Feed` subscribes to ``t360.KIND.ID.>`` (core NATS, buffering), reads the
  JetStream stream from the last header message on (a keyframe follows it: the first
  viewer starts at most one GOP back), then applies the buffered live messages,
  skipping what it already applied (``T360-N``). A gap in ``T360-N`` (this edge's NATS
  connection was down) makes the viewers skip to the next keyframe; the frames lost are
  counted.
- The origin gone (its entry not refreshed for ``STALE_S``): the stream stays with its
  viewers, ``producer_connected: false``; when an origin publishes the stream again the
  viewers resume at its first keyframe, on the same connection.
- Server-decoded viewers (``/ws/ID?decoded=1``): :class:`RemoteDecoders` stands in for the
  hub's decoder registry (``hub.decoders``, a server.hub.DecoderRegistry), so no edge
  decodes: a decoded fan-out is fed from ``t360.d.ID.*``, which the origin publishes while
  edges ask for it.
- This edge's viewer counts go to the ``t360_edges`` bucket every second.
"""
from __future__ import annotations

import asyncio
import collections
import logging
import time

import numpy as np

from viewer_py.format.records import StreamHeader, parse_record, peek

from ..hub import OutOfOrderRecord, Stream
from ..server_decode import DecodedFanout
from ..state import ServerState
from .link import (
    H_INGEST, H_N, H_ORIGIN, JS_STREAM, REFRESH_S, STALE_S, decode_demand_subject, subject,
)

log = logging.getLogger("tele360.cluster")

LINGER_S = 1.0  # keep a feed this long after its last viewer left
LIST_KEYS_EVERY = 3  # refreshes: list the buckets' keys every 3 s, read the known ones every second


class Feed:
    """NATS -> one hub stream (records ``s`` into an EdgeStream, or ``d`` into a decoded fan-out)."""

    def __init__(self, link, kind: str, target: Stream):
        self.link = link
        self.kind = kind
        self.target = target
        self.stream_id = target.id
        self.sub = None
        self.catching_up = True
        self._buffer: list = []
        self.origin: str | None = None
        self.n = 0
        self.applied = 0
        self.replayed = 0  # messages read from JetStream at the start
        self.lost = 0  # frames missed in gaps (this edge's connection was down)
        self.gaps = 0
        self.errors = 0
        self.started_at = time.monotonic()
        self.first_frame_s: float | None = None
        self.task: asyncio.Task | None = None
        # origin ingest -> this edge's hub, live frames only; the last 300 (10 s at 30 fps)
        self.hop_ms: collections.deque[float] = collections.deque(maxlen=300)

    async def start(self) -> None:
        self.sub = await self.link.nc.subscribe(subject(self.kind, self.stream_id), cb=self._on_msg,
                                                pending_bytes_limit=256 * 1024 * 1024)
        self.task = asyncio.get_running_loop().create_task(self._catch_up(), name=f"feed:{self.kind}.{self.stream_id}")

    async def _on_msg(self, msg) -> None:
        if self.catching_up:
            self._buffer.append(msg)
        else:
            self._apply(msg.subject, msg.data, msg.headers or {})

    async def _catch_up(self) -> None:
        from nats.js.errors import NotFoundError

        js = self.link.js
        try:
            last = await js.get_msg(JS_STREAM, subject=subject(self.kind, self.stream_id, "h"), direct=True)
            seq = last.seq
            while True:
                m = await js.get_msg(JS_STREAM, seq=seq, subject=subject(self.kind, self.stream_id), next=True, direct=True)
                if self._reached_live(m.headers or {}):
                    break  # the live subscription has the rest (reading slower than the stream never ends)
                self._apply(m.subject, m.data or b"", m.headers or {})
                self.replayed += 1
                seq = m.seq + 1
        except NotFoundError as e:  # nothing stored (yet), or read to the end ...
            self.link.check_failure(e)  # ... or the stream itself is gone (a restarted NATS): set it up again
        except Exception as e:  # noqa: BLE001 - JetStream unavailable: start live at the next keyframe
            log.warning("edge: jetstream replay failed; waiting for the next keyframe",
                        extra={"kv": {"stream": self.stream_id, "kind": self.kind, "error": f"{type(e).__name__}: {e}"}})
        for msg in self._buffer:
            self._apply(msg.subject, msg.data, msg.headers or {})
        self._buffer.clear()
        self.catching_up = False
        log.info("edge feed live", extra={"kv": {"stream": self.stream_id, "kind": self.kind, "replayed": self.replayed}})

    def _reached_live(self, headers: dict) -> bool:
        """Is this stored message already in the live buffer (same origin, T360-N at or past
        the first buffered one)?"""
        if not self._buffer:
            return False
        first = self._buffer[0].headers or {}
        try:
            return (headers.get(H_ORIGIN) == first.get(H_ORIGIN)
                    and int(headers.get(H_N, "0")) >= int(first.get(H_N, "0")))
        except ValueError:
            return False

    def _apply(self, subj: str, data: bytes, headers: dict) -> None:
        origin = headers.get(H_ORIGIN)
        try:
            n = int(headers.get(H_N, "0"))
        except ValueError:
            n = 0
        if origin is not None and origin == self.origin:
            if n <= self.n:
                return  # already applied (read from JetStream, then live again)
            if n != self.n + 1:
                self.gaps += 1
                self.lost += n - self.n - 1
                self.target.restart_sequence()  # the viewers' decoders lost references: next keyframe
        elif origin is not None:
            if self.origin is not None:
                log.info("edge: stream now from a new origin", extra={"kv": {"stream": self.stream_id, "origin": origin}})
                self.target.restart_sequence()
            self.origin = origin
        self.n = n
        part = subj.rsplit(".", 1)[-1]
        try:
            if part == "h":
                if data != self.target.header_item.data:
                    rec, _ = parse_record(data)
                    if isinstance(rec, StreamHeader):
                        self.target.set_header(rec)
                return
            if part == "a":  # the sound: on the viewers' audio path, whatever the frames do
                meta = peek(data)
                if not meta.is_audio:
                    raise ValueError(f"a record of kind 0x{meta.kind:02x} on the audio subject")
                self.target.publish_audio(data, meta)
                self.applied += 1
                return
            self._publish(data, headers)
        except Exception as e:  # noqa: BLE001 - one bad message must not stop the feed
            self.errors += 1
            log.warning("edge: message refused", extra={"kv": {"stream": self.stream_id, "error": f"{type(e).__name__}: {e}"}})

    def _publish(self, data: bytes, headers: dict) -> None:
        meta = peek(data)
        try:
            item = self.target.publish(data, meta)
        except OutOfOrderRecord:  # the origin's sequence started over (loop, producer reconnect)
            self.target.restart_sequence()
            item = self.target.publish(data, meta)
        wall = headers.get(H_INGEST)
        if wall:  # latency from the origin's ingest (wall clock), not from this edge's receive
            age_ns = time.time_ns() - int(wall)
            item.ingest_ns = time.monotonic_ns() - age_ns
            if not self.catching_up:
                self.hop_ms.append(age_ns / 1e6)
        self.applied += 1
        if self.first_frame_s is None:
            self.first_frame_s = round(time.monotonic() - self.started_at, 3)

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
        if self.sub is not None:
            try:
                await self.sub.unsubscribe()
            except Exception:  # noqa: BLE001 - the connection is closing anyway
                pass
            self.sub = None

    def stats(self) -> dict:
        hop = np.array(self.hop_ms) if self.hop_ms else None
        return {"kind": self.kind, "live": not self.catching_up, "replayed": self.replayed, "applied": self.applied,
                "gaps": self.gaps, "frames_lost": self.lost, "errors": self.errors, "origin": self.origin,
                "first_frame_s": self.first_frame_s,
                "nats_hop_ms": None if hop is None else {  # origin hub ingest -> this edge's hub publish
                    "p50": round(float(np.percentile(hop, 50)), 3), "p99": round(float(np.percentile(hop, 99)), 3),
                    "samples": int(hop.size)}}


class EdgeStream(Stream):
    """A hub stream whose records come from NATS while it has viewers."""

    def __init__(self, cluster: "EdgeCluster", stream_id: str, header: StreamHeader, source: str, queue_frames: int):
        super().__init__(stream_id, header, source, queue_frames)
        self.cluster = cluster
        self.origin_alive = True
        self.feed: Feed | None = None

    def subscribe(self, *args, **kw):
        v = super().subscribe(*args, **kw)
        self.cluster.demand(self)
        return v

    def unsubscribe(self, viewer) -> None:
        super().unsubscribe(viewer)
        if not self.viewers:
            self.cluster.idle(self)

    def stats(self) -> dict:
        d = super().stats()
        d["cluster"] = {"edge": self.cluster.edge_id, "origin_alive": self.origin_alive,
                        "feed": self.feed.stats() if self.feed else None}
        return d


class RemoteDecoder:
    """A :class:`server.hub.Decoder` for one stream: decoded records from the origin."""

    def __init__(self, registry: "RemoteDecoders", source: Stream):
        self.registry = registry
        self.source = source
        self.fanout = DecodedFanout(self, source.header, source.queue_frames)
        self.feed = Feed(registry.cluster.link, "d", self.fanout)
        self.running = True
        self.task = asyncio.get_running_loop().create_task(self._start(), name=f"remote-decoder:{source.id}")

    async def _start(self) -> None:
        await self.registry.cluster.ask_decode(self.source.id)
        await self.feed.start()

    def stop(self) -> None:
        if not self.running:
            return
        self.running = False
        self.fanout.close()
        self.task.cancel()
        asyncio.get_running_loop().create_task(self.feed.stop())

    def stats(self) -> dict:
        return {"stream": self.source.id, "viewers": len(self.fanout.viewers), "running": self.running,
                "decoded_at": "origin", "feed": self.feed.stats(), "gop_cached": len(self.fanout.gop)}


class RemoteDecoders:
    """The edge's :class:`server.hub.DecoderRegistry` (``hub.decoders``): nothing decodes
    here; each decoder is fed what the origin decoded."""

    def __init__(self, cluster: "EdgeCluster"):
        self.cluster = cluster
        self.hub = cluster.hub
        self.decoders: dict[str, RemoteDecoder] = {}
        self.started = 0

    def get_or_start(self, source: Stream) -> RemoteDecoder:
        d = self.decoders.get(source.id)
        if d is not None and d.running and d.source is source:
            return d
        if d is not None:
            self.stop(d)
        d = self.decoders[source.id] = RemoteDecoder(self, source)
        self.started += 1
        return d

    def stop(self, decoder: RemoteDecoder) -> None:
        decoder.stop()
        if self.decoders.get(decoder.source.id) is decoder:
            del self.decoders[decoder.source.id]

    def close_all(self) -> None:
        for d in list(self.decoders.values()):
            d.stop()
        self.decoders.clear()

    def stats(self) -> list[dict]:
        return [d.stats() for d in self.decoders.values()]


class EdgeCluster:
    def __init__(self, state: ServerState, link):
        self.state = state
        self.link = link
        self.hub = state.hub
        cfg = state.config
        self.edge_id = cfg.edge_name or f"edge-{link.instance}"
        self.decoders = RemoteDecoders(self)
        self._idle: dict[str, asyncio.TimerHandle] = {}
        self._tasks: list[asyncio.Task] = []
        self.streams_seen: dict[str, dict] = {}
        self.edges_seen: dict[str, dict] = {}

    async def start(self) -> None:
        self.hub.decoders = self.decoders  # decoded viewers here get what the origin decoded
        await self.sync_streams()  # the stream list is there before the first request
        self.link.on_recovered.append(self._after_recovery)
        self._tasks = [asyncio.get_running_loop().create_task(self._refresher(), name="edge-kv")]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for s in list(self.hub.streams.values()):
            if isinstance(s, EdgeStream) and s.feed is not None:
                await s.feed.stop()
        try:
            await asyncio.wait_for(self.link.kv_edges.delete(self.edge_id), 1.0)
        except Exception:  # noqa: BLE001 - it expires anyway
            pass
        await self.link.close()

    # ---- feeds ------------------------------------------------------------------------------
    def demand(self, stream: EdgeStream) -> None:
        h = self._idle.pop(stream.id, None)
        if h is not None:
            h.cancel()
        if stream.feed is None:
            stream.feed = Feed(self.link, "s", stream)
            asyncio.get_running_loop().create_task(stream.feed.start())
            log.info("edge subscribed", extra={"kv": {"stream": stream.id, "edge": self.edge_id}})

    def idle(self, stream: EdgeStream) -> None:
        if stream.id not in self._idle:
            self._idle[stream.id] = asyncio.get_running_loop().call_later(LINGER_S, self._release, stream)

    def _release(self, stream: EdgeStream) -> None:
        self._idle.pop(stream.id, None)
        if stream.viewers or stream.feed is None:
            return
        feed, stream.feed = stream.feed, None
        asyncio.get_running_loop().create_task(feed.stop())
        stream.restart_sequence()  # the GOP cache goes stale without a feed
        log.info("edge unsubscribed", extra={"kv": {"stream": stream.id, "edge": self.edge_id}})

    async def ask_decode(self, stream_id: str) -> None:
        try:
            await self.link.nc.publish(decode_demand_subject(stream_id), self.edge_id.encode())
        except Exception as e:  # noqa: BLE001 - asked again next second
            log.debug("decode demand failed: %s", e)

    # ---- stream list and viewer counts ----------------------------------------------------
    async def sync_streams(self, list_keys: bool = True) -> None:
        """The hub's streams = the bucket's streams (kept while they have viewers)."""
        known = None if list_keys else list(self.streams_seen)
        entries = await self.link.entries(self.link.kv_streams, known)
        self.streams_seen = entries
        now = time.time()
        ready = self.link.ready_since
        # JetStream just set up again after an outage: the origins have not re-put their
        # entries yet; a stream missing now is not gone
        settling = ready is None or (self.link.recoveries > 0 and time.monotonic() - ready < STALE_S)
        cfg = self.state.config
        for sid, e in entries.items():
            fresh = now - float(e.get("updated", 0)) < STALE_S
            s = self.hub.get(sid)
            if s is None:
                if not fresh:
                    continue
                try:
                    header = StreamHeader.from_json(e["header"])
                except Exception as err:  # noqa: BLE001
                    log.warning("edge: bad stream entry", extra={"kv": {"stream": sid, "error": str(err)}})
                    continue
                s = self.hub.add(EdgeStream(self, sid, header, e.get("source", "ingest"), cfg.queue_frames))
                log.info("edge: stream listed", extra={"kv": {"stream": sid, "source": s.source}})
            if isinstance(s, EdgeStream):
                if s.feed is None and fresh and e.get("header") != s.header.to_json():
                    try:  # the producer changed its header: pages and new viewers get the new one
                        s.set_header(StreamHeader.from_json(e["header"]))
                    except Exception:  # noqa: BLE001 - keep the old one
                        pass
                s.origin_alive = fresh
                s.producer_connected = fresh and bool(e.get("producer_connected"))
        for sid, s in list(self.hub.streams.items()):
            if isinstance(s, EdgeStream) and sid not in entries and not settling:
                s.origin_alive = s.producer_connected = False
                if not s.viewers and s.feed is None:
                    self.hub.remove(sid)

    async def _after_recovery(self) -> None:
        """JetStream is back after an outage: list the streams (new ones pushed meanwhile) and
        put this edge's entry at once (a restarted NATS lost them). Feeds need nothing: their
        core subscriptions are restored by nats-py, and a gap in ``T360-N`` resyncs their
        viewers at the next keyframe."""
        await self.sync_streams(list_keys=True)
        await self.link.put_json(self.link.kv_edges, self.edge_id, self.describe())

    async def _refresher(self) -> None:
        rounds = 0
        while True:
            await asyncio.sleep(REFRESH_S)
            rounds += 1
            list_keys = rounds % LIST_KEYS_EVERY == 0  # new streams and edges show up within that
            try:
                await self.sync_streams(list_keys)
                await self.link.put_json(self.link.kv_edges, self.edge_id, self.describe())
                for sid, d in list(self.decoders.decoders.items()):
                    if d.fanout.viewers:
                        await self.ask_decode(sid)
                self.edges_seen = await self.link.entries(self.link.kv_edges, None if list_keys else list(self.edges_seen))
                self._allow_sibling_origins()
            except Exception as e:  # noqa: BLE001 - NATS reconnecting: next round
                log.debug("edge refresh failed: %s", e)

    def describe(self) -> dict:
        viewers = {sid: len(s.viewers) for sid, s in self.hub.streams.items() if s.viewers}
        decoded = {sid: len(d.fanout.viewers) for sid, d in self.decoders.decoders.items() if d.fanout.viewers}
        return {"id": self.edge_id, "url": self.public_url(), "viewers": viewers, "decoded_viewers": decoded,
                "total_viewers": sum(viewers.values()) + sum(decoded.values()), "updated": time.time()}

    def _allow_sibling_origins(self) -> None:
        """A page served by another edge fails over to this one: its origin may open our WebSockets."""
        allowed = self.state.config.allowed_origins
        for e in self.edges_seen.values():
            url = (e.get("url") or "").rstrip("/")
            if url.startswith(("http://", "https://")) and url not in allowed:
                allowed.append(url)

    def public_url(self) -> str:
        cfg = self.state.config
        if cfg.public_url:
            return cfg.public_url.rstrip("/")
        return self.state.base_url or f"http://{cfg.host}:{cfg.port}"

    def edge_urls(self) -> list[str]:
        """Every edge's base URL, this one first (the page fails over along this list)."""
        own = self.public_url()
        others = sorted(e["url"] for k, e in self.edges_seen.items() if k != self.edge_id and e.get("url"))
        return [own] + [u for u in others if u != own]

    def stats(self) -> dict:
        feeds = {sid: s.feed.stats() for sid, s in self.hub.streams.items() if isinstance(s, EdgeStream) and s.feed}
        return {"role": "edge", "id": self.edge_id, "nats": self.link.stats(), "feeds": feeds,
                "decoded": self.decoders.stats(), **self.describe()}
