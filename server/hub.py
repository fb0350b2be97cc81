"""Fan-out hub: one ``Stream`` per stream id, many ``Viewer`` queues per stream.

Transports (WebSocket, WebRTC data channel, the server-side decoder) all subscribe here:

    viewer = stream.subscribe(transport="ws")
    try:
        while True:
            item = await viewer.get()      # Item(kind="header"|"frame", data=bytes, ...)
            await send(item.data)
            viewer.mark_sent(item)
    finally:
        stream.unsubscribe(viewer)

Rules (design notes section 6):
- A late joiner starts at once from the latest keyframe: the stream keeps the current GOP
  and replays it to every new viewer, after the stream header. (Not a per-viewer playback
  cursor's streams, ``cache_gop = False``: their player publishes the GOP again for each
  joiner, so an idle cursor holds no records: server/sources/player.py.)
- A slow viewer never slows the producer or the other viewers: ``publish`` only appends to
  bounded per-viewer queues. When one overflows, that viewer's queue is emptied and it
  skips to the next keyframe (a P-frame without its reference is garbage).
- Renditions (docs/FORMAT.md 6.1): the hub holds one Stream per id, the primary; the same
  frames in other codecs are Streams of their own in ``primary.alternates`` (codec ->
  Stream, same id), fed by the same source. A viewer subscribes to one rendition:
  ``primary.rendition(codec)``.
- Audio (docs/FORMAT.md 5.4, docs/AUDIO.md) has a path of its own beside the frames: each
  viewer's ``audio`` queue, sent before any queued frame (after a pending header), never
  emptied by an overflow, a skip to a keyframe or a rung switch (only a new stream header
  clears it), bounded by ``AUDIO_QUEUE_PACKETS``; the stream keeps its last
  ``AUDIO_JOIN_S`` of audio for late joiners, who start their sound at once.
"""
from __future__ import annotations

import asyncio
import collections
import dataclasses
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from viewer_py.format.ladder import LadderError, half_rungs, rung_header, rungs_of
from viewer_py.format.records import (KIND_LADDER, FrameRecord, RecordError, RecordMeta, StreamHeader, peek,
                                     split_ladder)

from .adaptation import RungController

DEFAULT_QUEUE_FRAMES = 90  # 3 s at 30 fps: longer than a GOP, so a joiner's replay fits
DEFAULT_GOP_CACHE_BYTES = 64 * 1024 * 1024
LATENCY_WINDOW = 2000
AUDIO_QUEUE_PACKETS = 500  # 10 s of 20 ms packets: a viewer further behind loses its oldest sound
AUDIO_JOIN_S = 1.0  # the audio a late joiner is sent at once (it plays what is not already past)


@dataclass
class Item:
    kind: str  # "header" | "frame" | "audio"
    data: bytes  # what a viewer of rung 0 (or of a stream without a ladder) is sent
    frame_index: int = -1
    keyframe: bool = False
    capture_ts: float = 0.0
    ingest_ns: int = 0  # time.monotonic_ns() when the server received it
    rungs: tuple[bytes, ...] = ()  # a ladder frame: every rung's frame record, best first
    raw: bytes | None = None  # a ladder frame: the ladder record as received (what is recorded, relayed)

    @property
    def record_bytes(self) -> bytes:
        """The record as the producer sent it (recorders and the NATS origin keep this)."""
        return self.raw if self.raw is not None else self.data

    def variant(self, rung: int) -> "Item":
        """This frame as a viewer of ``rung`` gets it."""
        if rung == 0 or not self.rungs:
            return self
        return dataclasses.replace(self, data=self.rungs[rung], rungs=(), raw=None)


class Viewer:
    """One subscriber's bounded queue.

    Bounded twice: by ``maxsize`` frames (memory) and, when ``budget_s`` is set, by time: a
    frame that arrives while the oldest frame still queued for this viewer has waited longer
    than the budget empties the queue and the viewer skips to the next keyframe instead of
    falling further behind (docs/NETWORK.md). On a ladder stream, ``controller``
    (server/adaptation.py) picks the viewer's rung; a change takes effect at a keyframe, after
    that rung's header (which resets the viewer's decoders: from the keyframe on it decodes
    exactly that rung's own stream)."""

    _ids = 0

    def __init__(self, stream: "Stream", maxsize: int, transport: str, decoded: bool = False,
                 budget_s: float | None = None, controller: "RungController | None" = None):
        Viewer._ids += 1
        self.id = Viewer._ids
        self.stream = stream
        self.maxsize = maxsize
        self.transport = transport
        self.decoded = decoded
        self.budget_ns = None if budget_s is None else int(budget_s * 1e9)
        self.controller = controller
        self.rung = controller.rung if controller is not None else 0
        self.queue: collections.deque[Item] = collections.deque()
        self.audio: collections.deque[Item] = collections.deque(maxlen=AUDIO_QUEUE_PACKETS)  # the audio path
        self.audio_sent = 0
        self.audio_path = "records"  # how its sound goes out; "webrtc-track": an RTP track (server/webrtc.py)
        self.waiting_for_keyframe = False
        self.dropped = 0
        self.overflows = 0  # times the queue overflowed (each one a skip to the next keyframe)
        self.rung_switches = 0
        self.report: dict | None = None  # the viewer's own last report (server/viewing.py)
        self.sent = 0
        self.bytes_sent = 0
        self.closed = False
        self._event = asyncio.Event()
        self.connected_at = time.time()
        self.joined_ns = time.monotonic_ns()  # replayed GOP items predate it: not latency samples

    def _frames_queued(self) -> int:
        return sum(1 for i in self.queue if i.kind == "frame")

    def queue_delay_ns(self, now_ns: int | None = None) -> int:
        """How long the oldest frame queued for this viewer has waited (replayed frames count
        from the viewer's join)."""
        for i in self.queue:
            if i.kind == "frame":
                return (now_ns or time.monotonic_ns()) - max(i.ingest_ns, self.joined_ns)
        return 0

    def offer(self, item: Item) -> None:
        if self.closed:
            return
        if item.kind == "audio":
            self.audio.append(item)  # (whatever happens to the frames: skips, rung switches)
            self._event.set()
            return
        if item.kind == "header":
            # A new header resets the viewer's decoder: frames queued before it are useless.
            self.dropped += self._frames_queued()
            self.queue.clear()
            self.audio.clear()
            self._clamp_rung()
            self.queue.append(self.stream.header_for(self.rung))
            self.waiting_for_keyframe = True
            self._event.set()
            return
        if self.waiting_for_keyframe and not item.keyframe:
            self.dropped += 1
            return
        now_ns = time.monotonic_ns()
        late = self.budget_ns is not None and self.queue_delay_ns(now_ns) > self.budget_ns
        if late or self._frames_queued() >= self.maxsize:
            # Overflow: drop what is queued (keeping pending headers) and wait for a keyframe.
            self.dropped += self._drop_queued_frames() + (0 if item.keyframe else 1)
            self.overflows += 1
            if self.controller is not None:
                self.controller.on_overflow(now_ns / 1e9)
            self.waiting_for_keyframe = not item.keyframe
            if not item.keyframe:
                self._event.set()
                return
        if item.keyframe:
            self.waiting_for_keyframe = False
            self._switch_rung(now_ns / 1e9)
        self.queue.append(item.variant(self.rung))
        self._event.set()

    def _drop_queued_frames(self) -> int:
        """Empty the queue but for its pending headers (a decoder needs them before the next
        keyframe); how many records were dropped."""
        headers = [i for i in self.queue if i.kind == "header"]
        n = len(self.queue) - len(headers)
        self.queue.clear()
        self.queue.extend(headers)
        return n

    def _switch_rung(self, now: float) -> None:
        """At a keyframe: move to the rung the controller wants, after that rung's header. The
        controller also sees this queue's delay now (its link samples stop while a send is
        stuck behind a slow link). A step down with more than half the latency budget queued
        skips the old rung's frames still queued: they are what the link could not carry, and
        behind them the new rung's keyframe would wait (or overflow the budget and wait for
        the next one)."""
        if self.controller is None:
            return
        delay_ns = self.queue_delay_ns()
        want = min(self.controller.decide(now, queue_delay_s=delay_ns / 1e9), self.stream.n_rungs - 1)
        if want != self.rung:
            if want > self.rung and self.budget_ns is not None and delay_ns > self.budget_ns // 2:
                self.dropped += self._drop_queued_frames()
            self.rung = want
            self.rung_switches += 1
            self.queue.append(self.stream.header_for(want))

    def _clamp_rung(self) -> None:
        n = self.stream.n_rungs
        if self.controller is not None:
            self.controller.resize(n)
            self.rung = self.controller.rung
        self.rung = min(self.rung, n - 1)

    async def get(self) -> Item:
        """The next item to send: a pending header first, then audio before frames (sound is
        small and must not wait behind a keyframe), then frames."""
        while not self.queue and not self.audio:
            if self.closed:
                raise ConnectionAbortedError("viewer closed")
            self._event.clear()
            await self._event.wait()
        if self.audio and not (self.queue and self.queue[0].kind == "header"):
            return self.audio.popleft()
        return self.queue.popleft()

    def mark_sent(self, item: Item) -> None:
        if item.kind == "audio":
            self.audio_sent += 1
        self.sent += 1
        self.bytes_sent += len(item.data)
        if item.kind == "frame" and item.ingest_ns >= self.joined_ns:
            self.stream.latencies_ms.append((time.monotonic_ns() - item.ingest_ns) / 1e6)

    def close(self) -> None:
        self.closed = True
        self._event.set()

    def stats(self) -> dict:
        d = {
            "id": self.id, "transport": self.transport, "decoded": self.decoded,
            "queue_depth": self._frames_queued(), "dropped": self.dropped,
            "overflows": self.overflows, "queue_delay_ms": round(self.queue_delay_ns() / 1e6, 1),
            "sent": self.sent, "bytes_sent": self.bytes_sent, "waiting_for_keyframe": self.waiting_for_keyframe,
            "rung": self.rung, "rung_switches": self.rung_switches,
            "audio_sent": self.audio_sent, "audio_queued": len(self.audio), "audio_path": self.audio_path,
        }
        if self.controller is not None:
            d["adaptation"] = self.controller.stats()
        if self.report is not None:
            d["report"] = self.report
        return d


class OutOfOrderRecord(ValueError):
    pass


class NoRendition(LookupError):
    """The stream has no rendition in the codec a viewer asked for (the message lists those it
    has). WebSocket viewers get close code 4406, WebRTC offers HTTP 406."""


class Stream:
    """One live stream: its header, its current GOP, its viewers and its statistics."""

    def __init__(self, stream_id: str, header: StreamHeader, source: str, queue_frames: int = DEFAULT_QUEUE_FRAMES,
                 gop_max_frames: int | None = None, gop_max_bytes: int = DEFAULT_GOP_CACHE_BYTES):
        self.id = stream_id
        self.source = source  # "demo" | "recording" | "ingest"
        self.queue_frames = queue_frames
        self.viewers: set[Viewer] = set()
        self.gop: list[Item] = []
        # The GOP cache is bounded: a GOP longer than a viewer's queue could not be replayed
        # anyway. Past either limit the cache is dropped and late joiners wait for the next
        # keyframe (docs/SECURITY.md).
        self.gop_max_frames = gop_max_frames or queue_frames
        self.gop_max_bytes = gop_max_bytes
        self.gop_bytes = 0
        self.gop_overflows = 0
        self.producer_left_at: float | None = None  # time.monotonic() when an ingest producer left
        self.private = False  # a per-viewer playback cursor's stream, not in the hub (server/playback.py)
        self.cache_gop = True  # False: a cursor's; its player publishes the GOP again for each joiner
        self.decoder_key = stream_id  # its server decoder's key in the DecoderRegistry
        self.closed = False
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self.frames_in = 0
        self.bytes_in = 0
        self._recent: collections.deque[tuple[float, int]] = collections.deque(maxlen=300)  # (time, bytes)
        self.last_frame_index: int | None = None
        self.producer_connected = source != "ingest"
        self.listeners: list = []  # callables(item) run on publish (recorders, decoders)
        self.controls = None  # a playback controller for recording-backed streams (or None)
        self.alternates: dict[str, "Stream"] = {}  # other renditions (codec -> Stream), on the primary only
        self.audio_recent: collections.deque[Item] = collections.deque(maxlen=AUDIO_QUEUE_PACKETS)  # for joiners
        self.audio_in = 0
        self.set_header(header)

    # ---- producer side ----------------------------------------------------------------
    def set_header(self, header: StreamHeader) -> None:
        """(Re)start the stream with ``header``; viewers get it and resync at a keyframe.
        Raises ValueError for a header whose ladder is malformed."""
        try:
            rungs = rungs_of(header)
            items = [Item("header", rung_header(header, r).to_bytes()) for r in range(len(rungs))]
        except LadderError as e:
            raise ValueError(f"stream {self.id}: {e}") from None
        self.header = header
        self.rung_info = rungs
        self.rung_header_items = items
        self.header_item = Item("header", header.to_bytes())  # as the producer sent it (recorders, relays)
        self._rung_bytes: collections.deque[tuple[float, tuple[int, ...]]] = collections.deque(maxlen=300)
        self.gop = []
        self.gop_bytes = 0
        self.last_frame_index = None
        self.audio_recent.clear()
        for v in list(self.viewers):
            v.offer(self.header_item)
        for fn in self.listeners:
            fn(self.header_item)

    def restart_sequence(self) -> None:
        """A producer reconnected (or a recording looped): frame numbers may start over and
        viewers resume at the next keyframe."""
        self.last_frame_index = None
        self.gop = []
        self.gop_bytes = 0
        for v in self.viewers:
            v.waiting_for_keyframe = True

    def producer_gone(self) -> None:
        """The ingest producer left: free the GOP cache (a returning producer restarts at a
        keyframe anyway) and start the expiry clock (``Hub.expire``)."""
        self.producer_connected = False
        self.producer_left_at = time.monotonic()
        self.gop = []
        self.gop_bytes = 0

    def producer_back(self) -> None:
        self.producer_connected = True
        self.producer_left_at = None

    @property
    def n_rungs(self) -> int:
        return len(self.rung_header_items)

    def header_for(self, rung: int) -> Item:
        """The header item a viewer of ``rung`` gets (the stream's own without a ladder)."""
        if self.n_rungs == 1 and "ladder" not in (self.header.extra or {}):
            return self.header_item
        return self.rung_header_items[rung]

    def rung_rates_bps(self) -> list[float]:
        """Each rung's bit rate at the stream's frame rate: its mean frame size over the last
        few seconds x the header's fps (declared ``bitrate`` until measured). Not bytes per
        second as they came: a source running late (a busy machine) would make every rung
        look cheaper, viewers would climb, and overflow once it caught up."""
        now = time.monotonic()
        recent = [b for t, b in self._rung_bytes if now - t <= 5.0]
        if recent:
            fps = float(self.header.fps or 30.0)
            return [8 * fps * sum(b[r] for b in recent) / len(recent) for r in range(self.n_rungs)]
        return [float(r.get("bitrate") or 0.0) for r in self.rung_info]

    def publish(self, data: bytes, record: FrameRecord) -> Item:
        """Fan one frame (or ladder) record out to every viewer. Never blocks. Raises
        OutOfOrderRecord, or ValueError for a record that does not fit the header."""
        if self.last_frame_index is not None and record.frame_index <= self.last_frame_index:
            raise OutOfOrderRecord(
                f"frame {record.frame_index} arrived after frame {self.last_frame_index}: records must have increasing frame indices"
            )
        if record.n_views != self.header.views:
            raise ValueError(f"frame {record.frame_index} has {record.n_views} views, the stream header says {self.header.views}")
        item = Item("frame", data, record.frame_index, record.keyframe, record.timestamp, time.monotonic_ns())
        if peek(data).kind == KIND_LADDER or self.n_rungs > 1:
            self._split_rungs(item)
        self.last_frame_index = record.frame_index
        size = len(item.data) + sum(map(len, item.rungs[1:])) + len(item.raw or b"")  # what the cache holds
        if not self.cache_gop:
            pass
        elif record.keyframe:
            self.gop = [item]
            self.gop_bytes = size
        elif self.gop:
            if len(self.gop) >= self.gop_max_frames or self.gop_bytes + size > self.gop_max_bytes:
                self.gop = []  # too long to replay: joiners wait for the next keyframe
                self.gop_bytes = 0
                self.gop_overflows += 1
            else:
                self.gop.append(item)
                self.gop_bytes += size
        self.frames_in += 1
        self.bytes_in += len(item.record_bytes)
        self._recent.append((time.monotonic(), len(item.record_bytes)))
        for v in list(self.viewers):
            v.offer(item)
        for fn in self.listeners:
            fn(item)
        return item

    def publish_audio(self, data: bytes, meta: RecordMeta) -> Item:
        """Fan one audio record out on every viewer's audio path (docs/AUDIO.md). Never
        blocks, never waits for a keyframe."""
        item = Item("audio", data, meta.frame_index, False, meta.timestamp, time.monotonic_ns())
        self.audio_in += 1
        self.bytes_in += len(data)
        recent = self.audio_recent
        recent.append(item)
        while recent and recent[0].capture_ts < item.capture_ts - AUDIO_JOIN_S:
            recent.popleft()
        for v in list(self.viewers):
            v.offer(item)
        for fn in self.listeners:
            fn(item)
        return item

    def _split_rungs(self, item: Item) -> None:
        """A ladder record: every rung's frame record, checked against the header's ladder."""
        data = item.data
        if peek(data).kind != KIND_LADDER:
            raise ValueError(f"frame {item.frame_index}: the stream header declares a ladder of {self.n_rungs} "
                             "rungs: send ladder records (one LSB access unit per rung)")
        if "ladder" not in (self.header.extra or {}):
            raise ValueError(f"frame {item.frame_index} is a ladder record but the stream header has no "
                             "extra.ladder: declare the rungs in the header")
        try:  # (a half-resolution rung may differ in size, as the header declares: its own MSB)
            rungs = split_ladder(data, n_half=half_rungs(self.header))
        except RecordError as e:
            raise ValueError(f"frame {item.frame_index}: {e}") from None
        if len(rungs) != self.n_rungs:
            raise ValueError(f"frame {item.frame_index} carries {len(rungs)} rungs, the stream header's "
                             f"ladder has {self.n_rungs}: every frame must carry every rung")
        item.data, item.rungs, item.raw = rungs[0], rungs, data
        self._rung_bytes.append((time.monotonic(), tuple(len(r) for r in rungs)))

    # ---- renditions -------------------------------------------------------------------
    @property
    def renditions(self) -> list["Stream"]:
        """This stream (the primary) and its alternates, primary first."""
        return [self, *self.alternates.values()]

    def rendition(self, codec: str | None) -> "Stream | None":
        """The rendition in ``codec`` (None: the primary); None when there is none."""
        if codec is None or codec == self.header.codec:
            return self
        return self.alternates.get(codec)

    def require_rendition(self, codec: str | None) -> "Stream":
        """:meth:`rendition`, raising :class:`NoRendition` (naming the codecs there are) when
        there is none: what every viewer transport answers to an unknown ``?codec=``."""
        r = self.rendition(codec)
        if r is None:
            have = ", ".join(x.header.codec for x in self.renditions)
            raise NoRendition(f"stream {self.id} has no {str(codec)[:20]} rendition (it has {have})")
        return r

    # ---- viewer side ------------------------------------------------------------------
    def subscribe(self, transport: str = "ws", maxsize: int | None = None, decoded: bool = False,
                  budget_s: float | None = None, controller: RungController | None = None) -> Viewer:
        v = Viewer(self, maxsize or self.queue_frames, transport, decoded, budget_s, controller)
        v.offer(self.header_item)  # (a viewer queues the header of its own rung)
        for item in self.gop:  # late joiner: start at once from the latest keyframe
            v.offer(item)
        if not self.gop:
            v.waiting_for_keyframe = True
        for item in self.audio_recent:  # and its sound at once (what is past, it drops)
            v.offer(item)
        self.viewers.add(v)
        return v

    def unsubscribe(self, viewer: Viewer) -> None:
        viewer.close()
        self.viewers.discard(viewer)

    # ---- stats ------------------------------------------------------------------------
    def ingest_rates(self) -> tuple[float, float]:
        """(frames per second, bits per second) over the last few seconds."""
        now = time.monotonic()
        recent = [(t, b) for t, b in self._recent if now - t <= 5.0]
        if len(recent) < 2:
            return 0.0, 0.0
        span = max(recent[-1][0] - recent[0][0], 1e-6)
        return (len(recent) - 1) / span, 8 * sum(b for _, b in recent[1:]) / span

    def stats(self) -> dict:
        fps, bps = self.ingest_rates()
        lat = np.array(self.latencies_ms) if self.latencies_ms else None
        return {
            "id": self.id, "source": self.source, "producer_connected": self.producer_connected,
            "codec": self.header.codec, "views": self.header.views,
            "tile": [self.header.tile_width, self.header.tile_height], "fps": self.header.fps,
            "profile": self.header.profile, "ingest_fps": round(fps, 2), "bitrate_bps": round(bps),
            "frames_in": self.frames_in, "bytes_in": self.bytes_in, "last_frame_index": self.last_frame_index,
            "audio_in": self.audio_in,
            "gop_cached": len(self.gop), "gop_bytes": self.gop_bytes, "gop_overflows": self.gop_overflows,
            "viewers": [v.stats() for v in self.viewers],
            "server_latency_ms": None if lat is None else {
                "p50": round(float(np.percentile(lat, 50)), 3), "p99": round(float(np.percentile(lat, 99)), 3),
                "samples": int(lat.size)},
        }

    def close(self) -> None:
        self.closed = True
        for v in list(self.viewers):
            v.close()
        self.viewers.clear()
        for alt in self.alternates.values():
            alt.close()


# ---- server-side decoders, as the hub sees them ---------------------------------------------
class Decoder(Protocol):
    """One stream decoded once for all of its decoded viewers: server/server_decode.py's
    ServerDecoder at an origin, server/cluster/edge.py's RemoteDecoder on an edge."""

    source: Stream  # the stream of coded records it decodes
    fanout: Stream  # the decoded records' fan-out (its viewers are the decoded viewers)

    @property
    def running(self) -> bool: ...

    def stop(self) -> None: ...

    def stats(self) -> dict: ...


class DecoderRegistry(Protocol):
    """The running decoders of one hub, at most one per stream (keyed by
    ``Stream.decoder_key``). Implemented by server_decode.LocalDecoders and
    cluster/edge.RemoteDecoders; the hub holds one as ``hub.decoders``."""

    decoders: dict[str, Decoder]
    started: int  # how many decoders were ever started (tests count them)

    def get_or_start(self, source: Stream) -> Decoder: ...

    def stop(self, decoder: Decoder) -> None: ...

    def close_all(self) -> None: ...

    def stats(self) -> list[dict]: ...


class Hub:
    """All streams of a server, and the server-side decoders of their viewers.

    ``observers`` are told of every stream added or removed (the NATS origin publishes each
    one): ``on_add(stream)`` / ``on_remove(stream_id)``."""

    def __init__(self, decoders: DecoderRegistry | None = None):
        self.streams: dict[str, Stream] = {}
        self.decoders: DecoderRegistry | None = decoders  # None: this server decodes for nobody
        self.on_add: list[Callable[[Stream], None]] = []
        self.on_remove: list[Callable[[str], None]] = []

    def get(self, stream_id: str) -> Stream | None:
        return self.streams.get(stream_id)

    def add(self, stream: Stream) -> Stream:
        self.streams[stream.id] = stream
        for fn in list(self.on_add):
            fn(stream)
        return stream

    def remove(self, stream_id: str) -> None:
        for fn in list(self.on_remove):
            fn(stream_id)
        s = self.streams.pop(stream_id, None)
        if s:
            s.close()

    def decoder_of(self, stream: Stream) -> Decoder | None:
        """The running decoder of exactly this stream (not of a stream that replaced it)."""
        if self.decoders is None:
            return None
        d = self.decoders.decoders.get(stream.decoder_key)
        return d if d is not None and d.source is stream else None

    def private_decoders(self) -> int:
        """Decoders of per-viewer playback cursors (each costs a decoder of its own)."""
        if self.decoders is None:
            return 0
        return sum(1 for d in self.decoders.decoders.values() if d.source.private)

    def expire(self, idle_s: float) -> list[str]:
        """Remove ingest streams whose producers (of every rendition) left more than ``idle_s``
        ago (their viewers are closed with 1001); returns their ids."""
        now = time.monotonic()
        gone = [sid for sid, s in self.streams.items()
                if s.source == "ingest" and all(r.producer_left_at is not None and now - r.producer_left_at >= idle_s
                                                for r in s.renditions)]
        for sid in gone:
            self.remove(sid)
        return gone
