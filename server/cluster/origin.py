"""The origin: publishes every hub stream of this server to NATS (server/cluster/link.py).

Each stream gets a hub listener (like a recorder) that queues its records for one sender
task, which publishes them in order: the header on ``t360.s.ID.h`` (again before every
keyframe, so a late-joining edge finds a keyframe right after the last header message),
keyframes on ``.k``, other frames on ``.p``, the sound (audio records, docs/AUDIO.md) on
``.a``. The listener never blocks the hub.

Only decodable frames are published: after a restart of the frame sequence (a producer
reconnect, a recording loop or seek) the hub drops the P-frames before the next keyframe
for its own viewers, and so does the origin (a frame the hub did not put into its GOP is
one whose reference viewers may lack). When the send queue overflows or NATS refuses a
publish, the origin also skips to the next keyframe: edges never get a P-frame whose
reference was not published. Audio records need no reference: they are never held back for
a keyframe (one that does not fit the send queue is dropped alone).

Server-side decoding runs here, once per stream for the whole cluster: while some edge
asks for it (``t360.ctl.decode.ID``, repeated every few seconds by edges with decoded
viewers) the origin subscribes a decoded viewer (server/server_decode.py) and publishes
its records on ``t360.d.ID.*`` the same way.

The stream list lives in the ``t360_streams`` key-value bucket, refreshed every second and
at once when JetStream is set up again after a NATS outage (the link's ``on_recovered``).
"""
from __future__ import annotations

import asyncio
import collections
import logging
import time

from viewer_py.format.records import ENVELOPE_SIZE

from ..server_decode import subscribe_decoded
from ..state import ServerState

from .link import (
    H_INGEST, H_N, H_ORIGIN, REFRESH_S, decode_demand_subject, subject,
)

log = logging.getLogger("tele360.cluster")

SEND_QUEUE_BYTES = 64 * 1024 * 1024  # beyond this the origin drops to the next keyframe
DECODE_IDLE_S = 6.0  # stop decoding this long after the last edge asked for it
HEADER_ROOM = 512  # NATS message headers (T360-*) share max_payload with the record


class _Channel:
    """One subject hierarchy of one stream (``s`` records or ``d`` decoded records)."""

    def __init__(self, owner: "OriginPublisher", stream_id: str, kind: str):
        self.owner = owner
        self.stream_id = stream_id
        self.kind = kind
        self.n = 0  # messages published (T360-N)
        self.need_key = True  # drop frames until a keyframe (start, send queue overflow)
        self.send_broken = False  # a publish failed: the sender drops P-frames until a keyframe
        self.header: bytes | None = None
        self.published = 0
        self.skipped = 0

    def header_changed(self, data: bytes) -> None:
        self.header = data
        self.owner.enqueue(self, "h", data, 0)

    def frame(self, item, decodable: bool = True) -> None:
        if not decodable:
            self.need_key = True
        if self.need_key and not item.keyframe:
            self.skipped += 1
            return
        if item.keyframe:
            self.need_key = False
            if self.header is not None:  # a late joiner's replay starts at this header message
                self.owner.enqueue(self, "h", self.header, item.ingest_ns)
        self.owner.enqueue(self, "k" if item.keyframe else "p", item.record_bytes, item.ingest_ns)

    def audio(self, item) -> None:
        self.owner.enqueue(self, "a", item.data, item.ingest_ns)


class _StreamTap:
    """The hub listener of one origin stream."""

    def __init__(self, owner: "OriginPublisher", stream):
        self.stream = stream
        self.chan = owner.channel(stream.id, "s")
        self.chan.header_changed(stream.header_item.data)
        for item in stream.gop:  # attached mid-GOP: what is cached is decodable
            self.chan.frame(item)
        stream.listeners.append(self)

    def __call__(self, item) -> None:
        if item.kind == "header":
            self.chan.header_changed(item.data)
            return
        if item.kind == "audio":  # (beside the frames: no keyframe wait, docs/AUDIO.md)
            self.chan.audio(item)
            return
        gop = self.stream.gop
        self.chan.frame(item, decodable=item.keyframe or bool(gop and gop[-1] is item))

    def detach(self) -> None:
        try:
            self.stream.listeners.remove(self)
        except ValueError:
            pass


class _DecodedRelay:
    """A server-decoded viewer at the origin whose records go to ``t360.d.ID.*``."""

    def __init__(self, owner: "OriginPublisher", stream):
        self.owner = owner
        self.stream = stream
        self.chan = owner.channel(stream.id, "d")
        self.chan.need_key = True
        self.last_demand = time.monotonic()
        self.viewer = None
        self.task = asyncio.get_running_loop().create_task(self.run(), name=f"decoded-relay:{stream.id}")

    async def run(self) -> None:
        try:
            self.viewer = await subscribe_decoded(self.owner.hub, self.stream, transport="nats")
        except Exception as e:  # noqa: BLE001 - e.g. no decoder for this codec: edges get no decoded records
            log.warning("cannot decode for the cluster", extra={"kv": {"stream": self.stream.id, "error": str(e)}})
            return
        log.info("decoding for the cluster", extra={"kv": {"stream": self.stream.id}})
        try:
            while True:
                item = await self.viewer.get()
                if item.kind == "header":
                    self.chan.header_changed(item.data)
                else:
                    self.chan.frame(item)
                self.viewer.mark_sent(item)
        except (ConnectionAbortedError, asyncio.CancelledError):
            pass
        finally:
            if self.viewer is not None:
                self.viewer.stream.unsubscribe(self.viewer)  # the last one out stops the decoder
            log.info("decoding for the cluster stopped", extra={"kv": {"stream": self.stream.id}})

    def stop(self) -> None:
        self.task.cancel()


class OriginPublisher:
    def __init__(self, state: ServerState, link):
        self.state = state
        self.link = link
        self.hub = state.hub
        self.taps: dict[str, _StreamTap] = {}
        self.channels: dict[tuple[str, str], _Channel] = {}
        self.relays: dict[str, _DecodedRelay] = {}
        self._queue: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self.dropped = 0
        self.errors = 0
        self.published_bytes = 0

    # ---- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        cfg = self.state.config
        limit = self.link.max_payload - ENVELOPE_SIZE - HEADER_ROOM
        if cfg.max_record_bytes > limit:
            # Larger records are refused at ingest (close 1009 with the sizes), never half-published.
            log.info("ingest record limit lowered to the NATS payload limit",
                     extra={"kv": {"max_record_bytes": limit, "nats_max_payload": self.link.max_payload}})
            cfg.max_record_bytes = limit
        self._observe_hub()
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._sender(), name="origin-sender"),
                       loop.create_task(self._refresher(), name="origin-kv")]
        self._demand_sub = await self.link.nc.subscribe(decode_demand_subject("*"), cb=self._on_demand)
        self.link.on_recovered.append(self.put_entries)

    def _observe_hub(self) -> None:
        """Tap every stream the hub has and gets (sources and producers add theirs later)."""
        self.hub.on_add.append(self._tap)
        self.hub.on_remove.append(self._untap)
        for s in list(self.hub.streams.values()):
            self._tap(s)

    def _tap(self, stream) -> None:
        old = self.taps.pop(stream.id, None)
        if old is not None:
            old.detach()
        self.taps[stream.id] = _StreamTap(self, stream)
        log.info("stream published to nats", extra={"kv": {"stream": stream.id, "subject": subject("s", stream.id)}})

    def _untap(self, stream_id: str) -> None:
        tap = self.taps.pop(stream_id, None)
        if tap is not None:
            tap.detach()
        relay = self.relays.pop(stream_id, None)
        if relay is not None:
            relay.stop()

    async def stop(self) -> None:
        for r in list(self.relays.values()):
            r.stop()
        for t in self._tasks:
            t.cancel()
        for sid in {sid for sid, kind in self.channels if kind == "s"}:  # (the hub is emptied first)
            try:
                await asyncio.wait_for(self.link.kv_streams.delete(sid), 1.0)
            except Exception:  # noqa: BLE001 - best effort: the entry expires anyway
                pass
        await self.link.close()

    # ---- publishing ---------------------------------------------------------------------
    def channel(self, stream_id: str, kind: str) -> _Channel:
        ch = self.channels.get((stream_id, kind))
        if ch is None:
            ch = self.channels[(stream_id, kind)] = _Channel(self, stream_id, kind)
        return ch

    def enqueue(self, chan: _Channel, part: str, data: bytes, ingest_ns: int) -> None:
        if part != "h" and self._queued_bytes + len(data) > SEND_QUEUE_BYTES:
            self.dropped += 1
            if part != "a":
                chan.need_key = True  # edges must not get a P-frame without its reference
            return
        wall_ns = time.time_ns() - (time.monotonic_ns() - ingest_ns) if ingest_ns else 0
        self._queue.append((chan, part, data, wall_ns))
        self._queued_bytes += len(data)
        self._wake.set()

    async def _sender(self) -> None:
        nc = self.link.nc
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            chan, part, data, wall_ns = self._queue.popleft()
            self._queued_bytes -= len(data)
            if part == "k":
                chan.send_broken = False
            elif part == "p" and chan.send_broken:
                continue  # an earlier publish of this GOP failed: wait for the next keyframe
            chan.n += 1
            headers = {H_ORIGIN: self.link.instance, H_N: str(chan.n)}
            if wall_ns:
                headers[H_INGEST] = str(wall_ns)
            try:
                await nc.publish(subject(chan.kind, chan.stream_id, part), data, headers=headers)
                chan.published += 1
                self.published_bytes += len(data)
            except Exception as e:  # noqa: BLE001 - NATS down and its buffer full: resync at a keyframe
                self.errors += 1
                chan.send_broken = True
                if self.errors < 5 or self.errors % 100 == 0:
                    log.warning("nats publish failed", extra={"kv": {"stream": chan.stream_id, "error": f"{type(e).__name__}: {e}",
                                                                     "errors": self.errors}})

    # ---- stream list and decode demand ----------------------------------------------------
    async def put_entries(self) -> None:
        """Write every stream's entry (every second, and at once when JetStream is back
        after an outage: a restarted server has lost them)."""
        for sid, tap in list(self.taps.items()):
            s = tap.stream
            entry = {"id": sid, "source": s.source, "header": s.header.to_json(),
                     "producer_connected": s.producer_connected, "last_frame_index": s.last_frame_index,
                     "origin": self.link.instance, "updated": time.time()}
            try:
                await self.link.put_json(self.link.kv_streams, sid, entry)
            except Exception as e:  # noqa: BLE001 - NATS reconnecting (the link reports it): next round
                log.debug("kv put failed: %s", e)

    async def _refresher(self) -> None:
        while True:
            await self.put_entries()
            now = time.monotonic()
            for sid, r in list(self.relays.items()):
                if now - r.last_demand > DECODE_IDLE_S or r.task.done():
                    r.stop()
                    self.relays.pop(sid, None)
            await asyncio.sleep(REFRESH_S)

    async def _on_demand(self, msg) -> None:
        sid = msg.subject.rsplit(".", 1)[-1]
        r = self.relays.get(sid)
        if r is not None and not r.task.done():
            r.last_demand = time.monotonic()
            return
        stream = self.hub.get(sid)
        if stream is None:
            return
        try:
            self.relays[sid] = _DecodedRelay(self, stream)
        except Exception as e:  # noqa: BLE001 - no server decoder here: edges see no decoded records
            log.warning("cannot decode for the cluster", extra={"kv": {"stream": sid, "error": str(e)}})

    def stats(self) -> dict:
        return {"role": "origin", "nats": self.link.stats(), "streams": sorted(self.taps),
                "decoding": sorted(self.relays), "queued": len(self._queue), "dropped": self.dropped,
                "publish_errors": self.errors, "published_bytes": self.published_bytes,
                "channels": {f"{k[1]}.{k[0]}": {"published": c.published, "skipped": c.skipped}
                             for k, c in self.channels.items()}}
