"""Server-side decoding for viewers whose browser cannot decode the stream's codec
(HEVC in Chromium on Linux, say): docs/FORMAT.md section 5.1, docs/WEBRTC_AND_DECODE.md.

One ``ServerDecoder`` per stream, shared by every decoded viewer of that stream:

    viewer = await subscribe_decoded(hub, stream)   # (server/viewing.py does this for viewers)
    try:
        while True:
            item = await viewer.get()        # Item("header" | "frame", DecodedRecord bytes)
            await send(item.data)
            viewer.mark_sent(item)
    finally:
        viewer.stream.unsubscribe(viewer)    # the last one out stops the decoder

The hub holds its decoders as ``hub.decoders`` (a :class:`server.hub.DecoderRegistry`):
:class:`LocalDecoders` here; an edge of a NATS cluster puts its RemoteDecoders there instead
(server/cluster/edge.py), which receive what the origin decoded.

- Lazy: the decoder starts when the first decoded viewer joins (it first decodes the source
  stream's cached GOP, so that viewer starts at once from the latest keyframe) and stops
  when the last one leaves.
- The decoded records fan out through a ``DecodedFanout``: a hub ``Stream`` with the same
  rules as the source (bounded per-viewer queues, overflow -> skip to the next keyframe,
  late joiners replayed from the decoded GOP, which is kept).
- Decoding never blocks the event loop: the source stream's listener only appends the record
  to this decoder's input queue; a worker thread per stream parses and decodes (PyAV,
  ``StreamDecoder`` with slice threads); a second thread gathers the valid Gaussians' canvas
  bytes and compresses them (PyAV and zlib release the GIL, so the two stages overlap, and
  they take about the same time), and the results are published on the event loop in order.
- Falling behind: when a new keyframe arrives while a whole not-yet-started GOP is still
  waiting in the input queue, that waiting GOP is dropped as a whole (the GOP being decoded is
  always finished: a P-frame is never decoded without its reference, and no GOP is cut in
  half). The input queue therefore holds at most the rest of the current GOP plus one GOP.
- The header decoded viewers get is the stream header with ``extra["delivery"] = "decoded"``.
"""
from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import queue
import threading
import time

from viewer_py.codec.decoder import StreamDecoder
from viewer_py.decode.reassemble import planes_to_decoded_record
from viewer_py.format.records import DecodedRecord, FrameRecord, StreamHeader, parse_record, peek

from .hub import DecoderRegistry, Hub, Item, Stream, Viewer

log = logging.getLogger(__name__)

DECODED_QUEUE_MIN = 30  # frames; see subscribe_decoded
ZLIB_LEVEL = 1  # level 1: ~2x smaller than raw for ~40 ms per 2 MB frame (default profile)


def decoded_header(header: StreamHeader) -> StreamHeader:
    """The stream header a decoded viewer gets: the same, plus ``extra.delivery = "decoded"``."""
    return dataclasses.replace(header, extra={**(header.extra or {}), "delivery": "decoded"})


class DecodedFanout(Stream):
    """A hub ``Stream`` of decoded records; unsubscribing its last viewer stops the decoder."""

    def __init__(self, owner: "ServerDecoder", header: StreamHeader, queue_frames: int):
        self.owner = owner
        super().__init__(owner.source.id, decoded_header(header), source="decoded", queue_frames=queue_frames)

    def set_header(self, header: StreamHeader) -> None:
        if (header.extra or {}).get("delivery") != "decoded":
            header = decoded_header(header)
        super().set_header(header)

    def publish_decoded(self, data: bytes, rec: DecodedRecord, ingest_ns: int) -> Item | None:
        if self.last_frame_index is not None and rec.frame_index <= self.last_frame_index:
            self.restart_sequence()  # the producer started over (the decoder saw a keyframe)
        item = self.publish(data, rec)
        if ingest_ns:
            item.ingest_ns = ingest_ns  # latency measured from the source record's arrival
        return item

    def unsubscribe(self, viewer: Viewer) -> None:
        super().unsubscribe(viewer)
        if not self.viewers:
            self.owner.registry.stop(self.owner)


class _Marker:
    def __init__(self, kind: str, header: StreamHeader | None = None):
        self.kind = kind  # "header" | "restart" | "stop"
        self.header = header


class ServerDecoder:
    """Decodes one source stream once for all of its decoded viewers."""

    def __init__(self, registry: "LocalDecoders", source: Stream, loop: asyncio.AbstractEventLoop,
                 queue_frames: int | None = None):
        self.registry = registry
        self.source = source
        self.loop = loop
        self.header = source.header
        self.fanout = DecodedFanout(self, source.header, queue_frames or source.queue_frames)
        self._cond = threading.Condition()
        self._inq: collections.deque = collections.deque()  # source Items and _Markers
        self._stage2: queue.Queue = queue.Queue(maxsize=2)  # (DecodedPlanes, header, ingest_ns) | marker
        self._last_in: int | None = None
        self._stopped = False
        # statistics
        self.frames_in = 0
        self.frames_decoded = 0
        self.frames_published = 0
        self.frames_dropped = 0  # whole GOPs dropped because decoding fell behind
        self.gops_dropped = 0
        self.bytes_out = 0  # decoded record bytes produced (before fan-out)
        self.decode_s = 0.0
        self.pack_s = 0.0
        self.compress_s = 0.0
        self.started_at = time.monotonic()
        self._recent: collections.deque[tuple[float, int]] = collections.deque(maxlen=300)
        self.errors: list[str] = []
        self._decoder_thread = threading.Thread(target=self._decode_loop, name=f"decode-{source.id}", daemon=True)
        self._compress_thread = threading.Thread(target=self._compress_loop, name=f"deflate-{source.id}", daemon=True)
        # Seed with the source's current GOP so the first viewer starts at its keyframe.
        for item in source.gop:
            self._on_source_item(item)
        source.listeners.append(self._on_source_item)
        self._decoder_thread.start()
        self._compress_thread.start()
        self._watch = loop.create_task(self._watchdog())

    async def _watchdog(self) -> None:
        """Stop (closing the decoded viewers) when the source stream leaves the hub."""
        try:
            while not self._stopped:
                await asyncio.sleep(0.5)
                src = self.source
                gone = src.closed if src.private else self.registry.hub.get(src.id) is not src
                if gone:
                    self.registry.stop(self)
        except asyncio.CancelledError:
            pass

    # ---- event-loop side ----------------------------------------------------------------
    def _on_source_item(self, item: Item) -> None:
        """Source stream listener: runs on the event loop at every publish; never blocks."""
        if self._stopped:
            return
        if item.kind == "audio":  # decoded viewers get the sound as it is (nothing to decode)
            self.fanout.publish_audio(item.data, peek(item.data))
            return
        with self._cond:
            if item.kind == "header":
                self.frames_dropped += sum(1 for i in self._inq if isinstance(i, Item))
                self._inq.clear()
                self._last_in = None
                self._inq.append(_Marker("header", self.source.header))
            else:
                self.frames_in += 1
                if self._last_in is not None and item.frame_index <= self._last_in:
                    self._inq.append(_Marker("restart"))
                self._last_in = item.frame_index
                if item.keyframe:
                    self._drop_waiting_gops()
                self._inq.append(item)
            self._cond.notify()

    def _drop_waiting_gops(self) -> None:
        """A new keyframe arrived: drop every whole GOP still waiting (not started) in the
        input queue; the rest of the GOP being decoded is kept."""
        first_key = next((k for k, i in enumerate(self._inq) if isinstance(i, Item) and i.keyframe), None)
        if first_key is None:
            return
        kept = collections.deque()
        dropped = 0
        for k, i in enumerate(self._inq):
            if k >= first_key and isinstance(i, Item):
                dropped += 1
            else:
                kept.append(i)  # frames of the GOP in progress, and markers
        if dropped:
            self.frames_dropped += dropped
            self.gops_dropped += sum(1 for k, i in enumerate(self._inq) if k >= first_key and isinstance(i, Item) and i.keyframe)
            self._inq = kept

    def _publish(self, data: bytes, rec: DecodedRecord, ingest_ns: int) -> None:
        if self._stopped:
            return
        try:
            self.fanout.publish_decoded(data, rec, ingest_ns)
            self.frames_published += 1
        except Exception as e:  # never let one bad frame kill the loop callback
            self._error(f"publish frame {rec.frame_index}: {e}")

    def _set_header(self, header: StreamHeader) -> None:
        if not self._stopped:
            self.header = header
            self.fanout.set_header(header)

    def _error(self, msg: str) -> None:
        log.warning("server decoder %s: %s", self.source.id, msg)
        self.errors.append(msg)
        del self.errors[:-20]

    # ---- worker threads -----------------------------------------------------------------
    def _decode_loop(self) -> None:
        dec = StreamDecoder(self.header, threads="slice")
        while True:
            with self._cond:
                while not self._inq and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    break
                item = self._inq.popleft()
            if isinstance(item, _Marker):
                if item.kind == "header":
                    dec = StreamDecoder(item.header, threads="slice")
                    self._stage2.put(item)
                elif item.kind == "restart":
                    dec.reset()
                continue
            try:
                t0 = time.perf_counter()
                rec, _ = parse_record(item.data)
                if not isinstance(rec, FrameRecord):
                    continue
                out = dec.decode(rec)
                self.decode_s += time.perf_counter() - t0
                self.frames_decoded += len(out)
            except Exception as e:  # noqa: BLE001 - a bad record must not kill the decoder
                # A broken access unit: resynchronise at the next keyframe.
                self._error(f"frame {item.frame_index}: {e}")
                dec.reset()
                continue
            for planes in out:  # packing goes to the second thread: the stages then take
                self._stage2.put((planes, dec.header, item.ingest_ns))  # about the same time
        self._stage2.put(_Marker("stop"))

    def _compress_loop(self) -> None:
        while True:
            job = self._stage2.get()
            if isinstance(job, _Marker):
                if job.kind == "stop":
                    return
                self._call(self._set_header, job.header)
                continue
            planes, header, ingest_ns = job
            t0 = time.perf_counter()
            try:
                rec = planes_to_decoded_record(planes, header)
                t1 = time.perf_counter()
                data = rec.to_bytes(compress=True, level=ZLIB_LEVEL)
            except Exception as e:  # noqa: BLE001
                self._error(f"frame {planes.record.frame_index}: packing failed: {e}")
                continue
            self.pack_s += t1 - t0
            self.compress_s += time.perf_counter() - t1
            self.bytes_out += len(data)
            self._recent.append((time.monotonic(), len(data)))
            self._call(self._publish, data, rec, ingest_ns)

    def _call(self, fn, *args) -> None:
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop is closed: the server is shutting down
            self._stopped = True

    # ---- lifecycle ----------------------------------------------------------------------
    def stop(self, join: bool = False) -> None:
        if self._stopped:
            return
        self._stopped = True
        try:
            self.source.listeners.remove(self._on_source_item)
        except ValueError:
            pass
        with self._cond:
            self._inq.clear()
            self._cond.notify_all()
        self.fanout.close()
        try:
            current = asyncio.current_task()
        except RuntimeError:
            current = None
        if self._watch is not current and not self._watch.done():
            try:
                self._watch.cancel()
            except RuntimeError:  # its loop is already closed
                pass
        if join:
            self._decoder_thread.join(5)
            self._compress_thread.join(5)

    @property
    def running(self) -> bool:
        return not self._stopped

    @property
    def backlog(self) -> int:
        """Source frames waiting to be decoded."""
        with self._cond:
            return sum(1 for i in self._inq if isinstance(i, Item))

    def rates(self) -> tuple[float, float]:
        """Decoded output (frames per second, bits per second) over the last few seconds."""
        now = time.monotonic()
        recent = [(t, b) for t, b in list(self._recent) if now - t <= 5.0]
        if len(recent) < 2:
            return 0.0, 0.0
        span = max(recent[-1][0] - recent[0][0], 1e-6)
        return (len(recent) - 1) / span, 8 * sum(b for _, b in recent[1:]) / span

    def stats(self) -> dict:
        fps, bps = self.rates()
        n = max(self.frames_decoded, 1)
        return {
            "stream": self.source.id, "viewers": len(self.fanout.viewers), "running": self.running,
            "frames_in": self.frames_in, "frames_decoded": self.frames_decoded,
            "frames_published": self.frames_published, "frames_dropped": self.frames_dropped,
            "gops_dropped": self.gops_dropped, "backlog": self.backlog,
            "output_fps": round(fps, 2), "output_bitrate_bps": round(bps), "bytes_out": self.bytes_out,
            "ms_per_frame": {"decode": round(1e3 * self.decode_s / n, 2), "pack": round(1e3 * self.pack_s / n, 2),
                             "compress": round(1e3 * self.compress_s / n, 2)},
            "gop_cached": len(self.fanout.gop), "errors": self.errors[-5:],
            "viewer_stats": [v.stats() for v in self.fanout.viewers],
        }


class LocalDecoders:
    """The running server decoders of one hub (at most one per stream): this server's
    :class:`server.hub.DecoderRegistry`."""

    def __init__(self, hub: Hub):
        self.hub = hub
        self.decoders: dict[str, ServerDecoder] = {}
        self.started = 0  # how many decoders were ever started (tests count them)

    def get_or_start(self, source: Stream) -> ServerDecoder:
        # Keyed by decoder_key: the stream id, or a per-viewer playback cursor's own key.
        d = self.decoders.get(source.decoder_key)
        if d is not None and d.running and d.source is source:
            return d
        if d is not None:  # the stream was replaced (or its decoder stopped): start over
            self.stop(d)
        d = ServerDecoder(self, source, asyncio.get_running_loop())
        self.decoders[source.decoder_key] = d
        self.started += 1
        return d

    def stop(self, decoder: ServerDecoder) -> None:
        decoder.stop()
        if self.decoders.get(decoder.source.decoder_key) is decoder:
            del self.decoders[decoder.source.decoder_key]

    def close_all(self) -> None:
        for d in list(self.decoders.values()):
            d.stop(join=True)
        self.decoders.clear()

    def stats(self) -> list[dict]:
        return [d.stats() for d in self.decoders.values()]


def registry(hub: Hub) -> DecoderRegistry:
    """The hub's decoder registry (a LocalDecoders made on first use when it has none)."""
    if hub.decoders is None:
        hub.decoders = LocalDecoders(hub)
    return hub.decoders


async def subscribe_decoded(hub: Hub, stream: "Stream | str", maxsize: int | None = None,
                            transport: str = "ws") -> Viewer:
    """A viewer of ``stream``'s server-decoded records (starting the stream's decoder if it
    is the first). Same interface as ``Stream.subscribe``'s viewers: ``await get()``,
    ``mark_sent(item)``; end it with ``viewer.stream.unsubscribe(viewer)`` (the last one out
    stops the decoder). Raises KeyError for an unknown stream id."""
    source = hub.get(stream) if isinstance(stream, str) else stream
    if source is None:
        raise KeyError(f"no stream {stream!r}")
    dec = registry(hub).get_or_start(source)
    # Decoded records are large (~1 MB at the default profile, ~5 MB at paper): a viewer's
    # queue holds at most two GOPs of them (a late joiner's replay, one GOP, still fits).
    cap = max(2 * int(source.header.gop), DECODED_QUEUE_MIN)
    maxsize = min(maxsize or dec.fanout.queue_frames, cap)
    return dec.fanout.subscribe(transport=transport, maxsize=maxsize, decoded=True)
