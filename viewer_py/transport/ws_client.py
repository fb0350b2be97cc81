"""WebSocket client: ``ws://HOST[:PORT]/ws/STREAM[?decoded=1]`` -> records (bytes).

One binary message is one record (the stream header first, then frame records, or decoded
records for ``?decoded=1``); text messages (server notices) are skipped. With ``report`` (a
callable returning a dict, viewer_py/transport/live_stats.py) the client sends its result
as a JSON text message every ``report_interval`` seconds: the viewer's report the server
reads to choose its rung (server/routers/ws.py).

    async for data in ws_records("ws://127.0.0.1:8360/ws/demo"):
        rec, _ = parse_record(data)

    for data in iter_ws_records(url, max_records=100):   # the same, synchronous
        ...

A consumer slower than the stream (a decoder that cannot keep up) neither grows memory nor
falls behind without bound: the queue is bounded, as the server's hub bounds each viewer's
(docs/NETWORK.md "Bounded latency"), by **time**: ``latency_budget_s`` (the live viewer's
default 0.3 s; the raw record iterators have none unless asked) of
queued media (the capture-time span from the oldest queued frame to the newest), and by
``max_queue`` frames as a memory bound. Past the time bound the client skips to the newest
keyframe it holds, once it holds one after the oldest frame (so latency stays within the
budget plus one GOP, and a joiner's replayed GOP, which arrives at once, is kept); past the
memory bound it skips, or, holding no newer keyframe, drops the queued frames and waits for
the next one (a P-frame without its reference is garbage). Stream headers and sound are
never dropped. ``ClientStats.dropped``
counts the frames skipped, ``skips`` the times it skipped (``late_skips`` of them for the
budget).
"""
from __future__ import annotations

import asyncio
import collections
import json
import logging
import queue as _queue
import threading
import time
from dataclasses import dataclass, field
from typing import AsyncIterator, Callable, Iterator
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from ..format.records import DEFAULT_MAX_PAYLOAD, ENVELOPE_SIZE, RecordError, RecordMeta, peek

DEFAULT_MAX_QUEUE = 90  # frames: a memory bound (the time budget below is the latency bound)
DEFAULT_LATENCY_BUDGET_S = 0.3  # the hub's default (server/config.py latency_budget_ms)

log = logging.getLogger(__name__)


@dataclass
class ClientStats:
    records: int = 0
    bytes: int = 0
    dropped: int = 0  # frames skipped by the queue (budget or memory bound), never headers
    skips: int = 0  # times the queue skipped to a keyframe
    late_skips: int = 0  # ... of them because the queued media time passed the latency budget
    connects: int = 0
    reports: int = 0  # viewer reports sent (WebSocket only)
    errors: list = field(default_factory=list)


def _peek(data: bytes) -> RecordMeta | None:
    """The record's meta, or None for bytes that are not a record: the queue passes those on
    and the consumer's parse_record says what is wrong with them."""
    try:
        return peek(data)
    except RecordError:
        return None


def _is_picture(meta: RecordMeta | None) -> bool:
    """A frame record: what the queue's bounds count and skips drop (headers, sound and
    non-records always stay)."""
    return meta is not None and meta.is_frame


class RecordQueue:
    """A record queue bounded like the hub's viewer queues (module doc): by ``budget_s`` of
    queued media time (None or 0: no time bound) and by ``maxsize`` frames; past either, skip
    to the newest queued keyframe, or wait for the next one."""

    def __init__(self, maxsize: int = DEFAULT_MAX_QUEUE, stats: ClientStats | None = None,
                 budget_s: float | None = DEFAULT_LATENCY_BUDGET_S):
        self.maxsize = maxsize
        self.budget_s = budget_s or None
        self.q: collections.deque[bytes] = collections.deque()
        self._meta: collections.deque[RecordMeta | None] = collections.deque()  # peek() of each queued record
        self.stats = stats or ClientStats()
        self.waiting_for_keyframe = False
        self._event = asyncio.Event()

    def put(self, data: bytes) -> None:
        meta = _peek(data)
        self.stats.records += 1
        self.stats.bytes += len(data)
        if meta is None or meta.is_header or meta.is_audio:
            # headers (and non-records, for the parser to report) always pass; so does the
            # sound, never skipped with the picture (docs/AUDIO.md), and small
            self._append(data, meta)
        elif self.waiting_for_keyframe and not meta.keyframe:
            self.stats.dropped += 1
        else:
            self.waiting_for_keyframe = False
            self._append(data, meta)
            if self._frames() > self.maxsize:
                self._skip(self._late())
            elif self._late() and self._newer_keyframe():
                self._skip(True)
        self._event.set()

    def popleft(self) -> bytes:
        self._meta.popleft()
        return self.q.popleft()

    async def get(self) -> bytes:
        while not self.q:
            self._event.clear()
            await self._event.wait()
        return self.popleft()

    def _append(self, data: bytes, meta: RecordMeta | None) -> None:
        self.q.append(data)
        self._meta.append(meta)

    def _frames(self) -> int:
        return sum(1 for m in self._meta if _is_picture(m))

    def media_time_s(self) -> float:
        """Capture time of the newest queued frame minus the oldest's (0 for one frame or none;
        a producer's restarted clock, going back, counts as nothing)."""
        ts = [m.timestamp for m in self._meta if _is_picture(m)]
        return max(0.0, ts[-1] - ts[0]) if len(ts) > 1 else 0.0

    def _late(self) -> bool:
        return self.budget_s is not None and self.media_time_s() > self.budget_s

    def _newer_keyframe(self) -> bool:
        """A keyframe is queued after the oldest queued frame: skipping to it loses frames but
        keeps a decodable picture (without one, the time bound waits: dropping the frames would
        only show nothing until the next keyframe, which a skip then reaches anyway; a joiner's
        replayed GOP arrives at once and must not be dropped for its span)."""
        frames = [m for m in self._meta if _is_picture(m)]
        return any(m.keyframe for m in frames[1:])

    def _skip(self, late: bool) -> None:
        """Drop every frame before the newest queued keyframe (all of them if no keyframe but
        the oldest frame is queued: then wait for the next); headers and sound stay, in order."""
        frames = [i for i, m in enumerate(self._meta) if _is_picture(m)]
        keys = [i for i in frames[1:] if self._meta[i].keyframe]
        cut = keys[-1] if keys else len(self.q)
        kept = [(d, m) for i, (d, m) in enumerate(zip(self.q, self._meta))
                if i >= cut or not _is_picture(m)]
        self.stats.dropped += len(self.q) - len(kept)
        self.stats.skips += 1
        self.stats.late_skips += int(late)
        self.q = collections.deque(d for d, _ in kept)
        self._meta = collections.deque(m for _, m in kept)
        self.waiting_for_keyframe = not keys


def ws_url(url: str, decoded: bool | None = None) -> str:
    """Normalise a viewer URL; ``decoded`` True/False sets/clears ``?decoded=1``."""
    u = urlsplit(url)
    if u.scheme not in ("ws", "wss"):
        raise ValueError(f"not a WebSocket URL: {url!r} (expected ws://HOST/ws/STREAM or wss://...)")
    if decoded is None:
        return url
    q = [(k, v) for k, v in parse_qsl(u.query) if k != "decoded"]
    if decoded:
        q.append(("decoded", "1"))
    return urlunsplit((u.scheme, u.netloc, u.path, urlencode(q), u.fragment))


async def _send_reports(ws, report: Callable[[], dict | None], interval: float, stats: ClientStats) -> None:
    """Every ``interval`` s: ``report()`` as a JSON text message (until the connection ends)."""
    import websockets

    while True:
        await asyncio.sleep(interval)  # a period, not a wait for something
        try:
            r = report()
        except Exception as e:  # noqa: BLE001 - a broken report must not end the stream
            log.warning("viewer report failed: %s: %s", type(e).__name__, e)
            continue
        if r:
            try:
                await ws.send(json.dumps(r))
            except websockets.ConnectionClosed:
                return
            stats.reports += 1


async def ws_records(url: str, *, decoded: bool | None = None, max_queue: int = DEFAULT_MAX_QUEUE,
                     latency_budget_s: float | None = None, open_timeout: float = 10.0, stats: ClientStats | None = None,
                     max_message: int = DEFAULT_MAX_PAYLOAD + ENVELOPE_SIZE,
                     report: Callable[[], dict | None] | None = None, report_interval: float = 1.0,
                     **connect_kwargs) -> AsyncIterator[bytes]:
    """Records of one WebSocket connection, until the server closes it (no reconnecting
    here: see viewer_py/transport/live.py); ``max_queue``, ``latency_budget_s`` (None or 0,
    the default here: no time bound, every record a slow consumer can hold in ``max_queue``;
    the live viewer passes its budget) and ``report``: see the module doc. Raises OSError /
    websockets errors on failure."""
    import websockets

    stats = stats or ClientStats()
    rq = RecordQueue(max_queue, stats, latency_budget_s)
    url = ws_url(url, decoded)
    async with websockets.connect(url, max_size=max_message, open_timeout=open_timeout,
                                  compression=None, **connect_kwargs) as ws:
        stats.connects += 1
        done = asyncio.Event()

        async def reader():
            try:
                async for msg in ws:
                    if isinstance(msg, (bytes, bytearray, memoryview)):
                        rq.put(bytes(msg))
            finally:
                done.set()
                rq._event.set()

        task = asyncio.ensure_future(reader())
        reporter = asyncio.ensure_future(_send_reports(ws, report, report_interval, stats)) if report else None
        try:
            while True:
                if not rq.q:
                    if done.is_set():
                        break
                    rq._event.clear()
                    await rq._event.wait()
                    continue
                yield rq.popleft()
            if task.done() and not task.cancelled() and task.exception() is not None:
                raise task.exception()
        finally:
            task.cancel()  # and let it finish before the connection closes under it
            tasks = {task}
            if reporter is not None:
                reporter.cancel()
                tasks.add(reporter)
            try:
                await asyncio.shield(asyncio.wait(tasks, timeout=5))
            except BaseException:  # noqa: BLE001 - we may be being cancelled ourselves
                pass


class _ThreadedIterator:
    """Runs an async record generator on a private event loop in a thread; iterates it
    synchronously. ``close()`` (or leaving a ``with``) stops it."""

    _END = object()

    def __init__(self, agen_factory, max_records: int | None = None, buffer: int = 4):
        self._factory = agen_factory
        self._q: _queue.Queue = _queue.Queue(maxsize=buffer)
        self._max = max_records
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="tele360-client")
        self._thread.start()

    def _run(self):
        loop = asyncio.new_event_loop()
        self._loop = loop

        async def main():
            n = 0
            agen = self._factory()
            try:
                while True:
                    # Take the next item only once the consumer has room for it: what waits for
                    # the consumer waits in the generator's queue, where its bounds see it.
                    while self._q.full() and not self._stop.is_set():
                        await asyncio.sleep(0.005)  # (polling: never block the loop)
                    if self._stop.is_set():
                        return
                    try:
                        item = await agen.__anext__()
                    except StopAsyncIteration:
                        break
                    self._q.put_nowait(item)  # (only this thread puts)
                    n += 1
                    if self._max is not None and n >= self._max:
                        return
            except asyncio.CancelledError:
                return
            except BaseException as e:  # delivered to the consumer
                self._put_final(e)
                return
            finally:
                # close the generator chain here, in order (outer first), rather than leave it
                # to the loop's shutdown, which would close every generator at once
                try:
                    await agen.aclose()
                except BaseException:  # noqa: BLE001
                    pass
            self._put_final(self._END)

        try:
            self._task = loop.create_task(main())
            loop.run_until_complete(self._task)
            # like asyncio.run: finish what is left (reader tasks, peer connections) first
            for _ in range(5):  # closing generators can start tasks of their own
                loop.run_until_complete(loop.shutdown_asyncgens())
                pending = asyncio.all_tasks(loop)
                if not pending:
                    break
                for t in pending:
                    t.cancel()
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_default_executor())
        finally:
            loop.close()

    def _put_final(self, v):
        while not self._stop.is_set():
            try:
                self._q.put(v, timeout=0.1)
                return
            except _queue.Full:
                continue

    def __iter__(self):
        return self

    def __next__(self):
        return self.get()

    def get(self, timeout: float | None = None):
        """The next item; StopIteration at the end; TimeoutError after ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                item = self._q.get(timeout=0.1)
            except _queue.Empty:
                if not self._thread.is_alive() and self._q.empty():
                    raise StopIteration
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"nothing received within {timeout} s") from None
                continue
            if item is self._END:
                self._thread.join(5)
                raise StopIteration
            if isinstance(item, BaseException):
                self._thread.join(5)
                raise item
            return item

    def close(self):
        self._stop.set()
        loop, task = self._loop, self._task
        if loop is not None and task is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(task.cancel)
            except RuntimeError:
                pass
        self._thread.join(10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        self._stop.set()


def iter_ws_records(url: str, *, max_records: int | None = None, **kwargs) -> Iterator[bytes]:
    """Synchronous wrapper of :func:`ws_records` (an iterator with ``close()``)."""
    return _ThreadedIterator(lambda: ws_records(url, **kwargs), max_records)
