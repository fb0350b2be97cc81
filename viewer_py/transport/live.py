"""Live viewing from Python: a stream URL -> decoded frames.

    with open_live("ws://127.0.0.1:8360/ws/demo") as live:
        for frame in live:                 # DecodedFrame (viewer_py/decode/reassemble.py)
            g = frame.gaussians()
            frame.live.latency_ms, frame.rung  # glass-to-glass latency, ladder rung
        live.live_stats.snapshot()         # fps, latency p50/p95, behind, rung, ...

URLs:
- ``ws://HOST[:PORT]/ws/STREAM`` and ``wss://...``: the WebSocket transport;
- ``webrtc+http://HOST:PORT/STREAM`` (and ``webrtc+https://``): an aiortc data channel,
  signaled with ``POST http(s)://HOST:PORT/offer``; ``?codec=vp9`` on either transport asks
  for that rendition (docs/FORMAT.md 6.1);
- ``?decoded=1`` on either (or ``decoded=True``): the server decodes (docs/FORMAT.md 5.1)
  and the frames are rebuilt with ``reassemble_decoded``; otherwise the records are decoded
  here with ``StreamDecoder`` (PyAV). Both give bit-identical DecodedFrames.
- ``?rung=N`` (or ``rung=N``): pin rung N of a bitrate ladder (0 the best; docs/FORMAT.md
  5.3); without it the server picks the rung (server/adaptation.py), starting at the lowest.

Every frame handed out carries its live figures (``frame.live``, a LiveTiming:
glass-to-glass latency, behind, rung; viewer_py/transport/live_stats.py) and
``live.live_stats`` keeps them over the last seconds. Over the WebSocket the client sends
them to the server once a second (the viewer report the browser sends too; the server's rung
choice uses it). A rung switch (the new rung's header, then its keyframe) loses no frame:
what the old decoder still holds is flushed first, and from the keyframe on the frames are
exactly those of the new rung's own stream.

Reconnecting politely (viewer_py/transport/reconnect.py, the browser's policy): when the
connection fails or ends, wait (0.5 s, doubling up to ``max_backoff`` s, +-25 % jitter; at
least 3 s when the stream is full) and connect again, up to ``retries`` times in a row (None:
forever); a connection that delivered frames resets the count. Refusals that cannot get
better (no such stream, no such rendition, HTTP 4xx) are raised at once. After a reconnect the decoder restarts
at the header and keyframe the server sends first.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import AsyncIterator, Iterator
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit


from ..codec.decoder import DecodeError, StreamDecoder
from ..decode.reassemble import DecodedFrame, reassemble, reassemble_decoded
from ..format.records import AudioRecord, DecodedRecord, FrameRecord, RecordError, StreamHeader, parse_record
from .live_stats import REPORT_INTERVAL_S, LiveStats, LiveTiming
from .reconnect import BACKOFF, OFFER_STATUS_CODES, RAISE_AT_ONCE, close_action, retry_delay
from .ws_client import DEFAULT_LATENCY_BUDGET_S, DEFAULT_MAX_QUEUE, ClientStats, _ThreadedIterator, ws_records

MAX_AUDIO_KEPT = 30000  # audio packets a live client keeps (10 minutes of 20 ms)

log = logging.getLogger(__name__)


class LiveError(ConnectionError):
    """The stream cannot be viewed (and retrying will not help, or retries ran out)."""


@dataclass
class LiveURL:
    transport: str  # "ws" | "webrtc"
    url: str  # ws(s)://... for ws; http(s)://HOST:PORT for webrtc
    stream: str
    decoded: bool
    codec: str | None = None  # webrtc: the rendition asked for (ws keeps ?codec= in its url)
    rung: str | None = None  # webrtc: the rung pinned (ws keeps ?rung= in its url)


def parse_live_url(url: str, decoded: bool | None = None, rung: int | None = None) -> LiveURL:
    """``url`` as a LiveURL; ``decoded`` and ``rung`` (when given) replace the URL's
    ``?decoded=`` and ``?rung=``."""
    u = urlsplit(url)
    q = dict(parse_qsl(u.query))
    dec = decoded if decoded is not None else q.get("decoded", "").lower() in ("1", "true", "yes", "on")
    pin = str(rung) if rung is not None else (q.get("rung") or None)
    if u.scheme in ("ws", "wss"):
        parts = [p for p in u.path.split("/") if p]
        stream = parts[-1] if parts else ""
        rest = [(k, v) for k, v in parse_qsl(u.query) if k not in ("decoded", "rung")]
        rest += ([("decoded", "1")] if dec else []) + ([("rung", pin)] if pin is not None else [])
        return LiveURL("ws", urlunsplit((u.scheme, u.netloc, u.path, urlencode(rest), "")), stream, dec, rung=pin)
    if u.scheme in ("webrtc+http", "webrtc+https", "webrtc"):
        parts = [p for p in u.path.split("/") if p]
        if not u.netloc or not parts:
            raise ValueError(f"{url!r}: expected webrtc+http://HOST:PORT/STREAM")
        scheme = "https" if u.scheme == "webrtc+https" else "http"
        prefix = "/".join(parts[:-1])
        base = urlunsplit((scheme, u.netloc, ("/" + prefix) if prefix else "", "", ""))
        return LiveURL("webrtc", base, parts[-1], dec, q.get("codec") or None, pin)
    raise ValueError(f"{url!r}: not a live stream URL (ws://HOST/ws/STREAM, wss://..., webrtc+http://HOST:PORT/STREAM)")


def _close_code(e: BaseException | None) -> int | None:
    """The server's close code behind a connection error (a signaling refusal as the close
    code of the same meaning, reconnect.OFFER_STATUS_CODES), or None."""
    rcvd = getattr(e, "rcvd", None)  # websockets.ConnectionClosed
    if rcvd is not None and getattr(rcvd, "code", None) is not None:
        return rcvd.code
    status = getattr(e, "status", None)  # webrtc_client.SignalingError
    return OFFER_STATUS_CODES.get(status) if isinstance(status, int) else None


def _permanent(e: BaseException) -> bool:
    if _close_code(e) in RAISE_AT_ONCE:
        return True
    status = getattr(e, "status", None)
    if isinstance(status, int) and 400 <= status < 500 and status != 429:
        return True
    resp = getattr(e, "response", None)  # websockets.InvalidStatus (handshake refused)
    code = getattr(resp, "status_code", None)
    return isinstance(code, int) and 400 <= code < 500 and code != 429


def _refusal(e: BaseException) -> str:
    """The server's reason for a refusal, as a person reads it."""
    rcvd = getattr(e, "rcvd", None)
    if rcvd is not None and getattr(rcvd, "code", None) is not None:
        return f"the server refused: {rcvd.reason or 'connection closed'} (close code {rcvd.code})"
    code = getattr(getattr(e, "response", None), "status_code", None)  # a refused WebSocket handshake
    return f"the server refused the connection: HTTP {code}" if code else str(e)


class FrameDecoder:
    """Records (any mix of header, frame and decoded records) -> DecodedFrames. A new
    header (a rung switch, a restarted producer) starts a new decoder, after the frames the
    old one still held."""

    def __init__(self):
        self.header: StreamHeader | None = None
        self.decoder: StreamDecoder | None = None
        self.frames = 0
        self.errors = 0
        # the sound as it came (docs/AUDIO.md): decoded on demand (LiveStream.audio)
        self.audio: collections.deque[AudioRecord] = collections.deque(maxlen=MAX_AUDIO_KEPT)

    def push(self, data: bytes) -> list[DecodedFrame]:
        rec, _ = parse_record(data)
        if isinstance(rec, AudioRecord):
            self.audio.append(rec)
            return []
        if isinstance(rec, StreamHeader):
            out = self._flush()
            self.header = rec
            self.decoder = None if (rec.extra or {}).get("delivery") == "decoded" else StreamDecoder(rec)
            return out
        if self.header is None:
            return []  # a frame before any header (cannot happen with our server)
        if isinstance(rec, DecodedRecord):
            self.frames += 1
            return [reassemble_decoded(rec, self.header)]
        if isinstance(rec, FrameRecord):
            if self.decoder is None:
                self.decoder = StreamDecoder(self.header)
            try:
                out = [reassemble(p, self.header) for p in self.decoder.decode(rec)]
            except DecodeError as e:
                log.warning("live: %s; waiting for the next keyframe", e)
                self.errors += 1
                self.decoder.reset()
                return []
            self.frames += len(out)
            return out
        return []

    def _flush(self) -> list[DecodedFrame]:
        """The frames still inside the current decoder (none with PyAV's slice threads, but a
        decoder may hold some), decoded with the header they came under."""
        if self.decoder is None or self.header is None:
            return []
        try:
            out = [reassemble(p, self.header) for p in self.decoder.flush()]
        except DecodeError as e:
            log.warning("live: %s (flushing the decoder at a new header)", e)
            self.errors += 1
            return []
        self.frames += len(out)
        return out


class LiveStream:
    """An iterator of DecodedFrames from a live URL, reconnecting politely; a context manager."""

    def __init__(self, url: str, *, decoded: bool | None = None, rung: int | None = None, retries: int | None = 10,
                 max_backoff: float = BACKOFF.maximum, timeout: float = 15.0, max_frames: int | None = None,
                 max_queue: int = DEFAULT_MAX_QUEUE, latency_budget_ms: float | None = DEFAULT_LATENCY_BUDGET_S * 1000,
                 report_interval: float = REPORT_INTERVAL_S):
        if latency_budget_ms is not None and not 0 <= latency_budget_ms <= 60000:
            raise ValueError(f"latency_budget_ms={latency_budget_ms}: must be 0..60000 (0: no time budget)")
        self.target = parse_live_url(url, decoded, rung)
        self.retries = retries
        self.max_backoff = max_backoff
        self.timeout = timeout
        self.max_queue = max_queue
        self.latency_budget_s = latency_budget_ms / 1000 if latency_budget_ms else None
        self.report_interval = report_interval
        self.stats = ClientStats()
        self.live_stats = LiveStats()
        self.dec = FrameDecoder()
        self.header: StreamHeader | None = None
        self._max_frames = max_frames
        self._count = 0
        self._pending: collections.deque[tuple[DecodedFrame, float]] = collections.deque()  # (frame, decoded at)
        # One record handed over at a time: records waiting for a slow decoder wait in the
        # client's queue, where the latency budget sees them (last: it starts the connection).
        self._it = _ThreadedIterator(self._records, None, buffer=1)

    def audio(self, start: float, seconds: float):
        """The sound received so far, decoded (PyAV's Opus decoder) from capture time
        ``start`` for ``seconds`` (silence where none came), or None when the stream sent none."""
        from ..codec.audio import decode_to_timeline, fit_audio

        recs = [r for r in list(self.dec.audio) if start - 0.12 <= r.timestamp < start + seconds]
        if not recs:
            return None
        tl = decode_to_timeline(recs, start=start, channels=recs[0].channels)
        tl.pcm = fit_audio(tl.pcm, seconds)[0]
        return tl

    def report(self) -> dict:
        """The viewer report sent to the server every ``report_interval`` s (live_stats.py)."""
        return self.live_stats.report(dropped=self.stats.dropped)

    def _connect(self) -> AsyncIterator[bytes]:
        t = self.target
        if t.transport == "ws":
            return ws_records(t.url, max_queue=self.max_queue, latency_budget_s=self.latency_budget_s, open_timeout=self.timeout, stats=self.stats,
                              report=self.report, report_interval=self.report_interval)
        from .webrtc_client import webrtc_records

        return webrtc_records(t.url, t.stream, decoded=t.decoded, timeout=self.timeout,
                              max_queue=self.max_queue, latency_budget_s=self.latency_budget_s,
                              stats=self.stats, codec=t.codec, rung=t.rung)

    async def _records(self) -> AsyncIterator[bytes]:
        failures = 0
        while True:
            delivered = 0
            err: BaseException | None = None
            try:
                async with contextlib.aclosing(self._connect()) as records:
                    async for data in records:
                        delivered += 1
                        yield data
            except asyncio.CancelledError:
                raise
            except Exception as e:  # noqa: BLE001 - every connection error is retried or raised
                err = e
                self.stats.errors.append(f"{type(e).__name__}: {e}")
                if _permanent(e):
                    raise LiveError(f"{self.target.url}: {_refusal(e)}") from e
            if delivered > 1:
                failures = 0  # it worked for a while: start the backoff over
            failures += 1
            if self.retries is not None and failures > self.retries:
                raise LiveError(f"{self.target.url}: gave up after {self.retries} reconnects"
                                + (f" (last error: {err})" if err else " (the server kept closing the stream)"))
            delay = retry_delay(failures, close_action(_close_code(err))[1],
                                dataclasses.replace(BACKOFF, maximum=self.max_backoff))
            # DEBUG: a command line's one line is its final error, which names the last failure.
            log.debug("live: connection %s; reconnecting in %.1f s", f"failed ({err})" if err else "ended", delay)
            await asyncio.sleep(delay)

    def __iter__(self) -> Iterator[DecodedFrame]:
        return self

    def __next__(self) -> DecodedFrame:
        return self.next_frame()

    def next_frame(self, timeout: float | None = None) -> DecodedFrame:
        """The next decoded frame; TimeoutError after ``timeout`` s without one (None: wait)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending:
            if self._max_frames is not None and self._count >= self._max_frames:
                self.close()
                raise StopIteration
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise self._timeout(timeout)
            try:
                data = self._it.get(left)  # StopIteration at the end, LiveError when retries ran out
            except TimeoutError:
                raise self._timeout(timeout) from None
            try:
                frames = self.dec.push(data)
            except RecordError as e:
                log.warning("live: bad record: %s", e)
                continue
            decoded_at = time.time()
            self.header = self.dec.header
            self._pending.extend((f, decoded_at) for f in frames)
        self._count += 1
        frame, decoded_at = self._pending.popleft()
        ladder = (frame.header.extra or {}).get("ladder")
        frame.live = LiveTiming(capture_time=frame.record.timestamp, decoded_at=decoded_at, delivered_at=time.time(),
                                rung=frame.rung, rungs=len(ladder) if isinstance(ladder, list) else None)
        self.live_stats.on_frame(frame.live, frame.frame_index, frame.record.keyframe)
        return frame

    def _timeout(self, timeout: float) -> TimeoutError:
        last = self.stats.errors[-1] if self.stats.errors else None
        return TimeoutError(f"{self.target.url}: no frame within {timeout:g} s"
                            + (f" (last error: {last})" if last else ""))

    def close(self) -> None:
        self._it.close()

    def __enter__(self) -> "LiveStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_live(url: str, **kwargs) -> LiveStream:
    """Decoded frames of the live stream at ``url`` (see the module doc); ``close()`` it or use
    ``with``. Keyword arguments: decoded, rung, retries, max_backoff, timeout, max_frames,
    max_queue, latency_budget_ms, report_interval."""
    return LiveStream(url, **kwargs)


def snapshot_frame(url: str, timeout: float = 30.0, **kwargs) -> DecodedFrame:
    """The first decoded frame of a live stream (for ``tele360 snapshot ws://...``)."""
    with open_live(url, timeout=min(timeout, 15.0), **kwargs) as live:
        try:
            return live.next_frame(timeout)
        except StopIteration:
            raise LiveError(f"{url}: the stream ended before a frame arrived") from None
