"""Producer SDK: push a live stream to a Tele360 server's ``/ingest/{stream}`` WebSocket.

    async with Producer("ws://server:8360/ingest/alice", token) as p:
        await p.send_header(encoder.header)
        for maps in camera_frames():
            for rec in encoder.encode(maps):
                await p.send_record(rec)

A ladder stream (codec/ladder.py LadderEncoder, docs/FORMAT.md 5.3) is sent the same way: its
header declares the rungs, and each ladder record carries the MSB access unit once and every
rung's LSB access unit, so the uplink per frame is MSB + the rungs' LSBs + a fixed part of
16 + 52 + 36 x views + 8 + 4 x rungs bytes; the server cuts it into each rung's frame records.

Sound goes beside the frames (docs/AUDIO.md): :meth:`Producer.send_audio` takes Opus packets
as audio records (or their bytes), :meth:`Producer.send_pcm` takes float32 PCM at 48 kHz and
encodes it (libopus, 20 ms packets); either way the timestamps are capture times on the
frames' clock, so the sample captured with a frame carries that frame's timestamp. Declare
the sound in the header (``extra.audio``, :func:`~viewer_py.codec.audio.audio_header_extra`)
so viewers can prepare their decoder.

Records are sent one per binary message. The server answers a refused record with a JSON
text message ``{"error": ..., "kind": ..., "frame": ...}`` and keeps the connection; the
producer collects them in :attr:`Producer.errors` and calls ``on_error`` (default: log a
warning). A closed connection (wrong token, message too big...) raises
:class:`ProducerError` from the next send, with the server's close code and reason.
To continue a stream after a reconnect, send the same header again (frame numbers may
then start over; viewers resume at the next keyframe).
"""
from __future__ import annotations

import asyncio
import json
import logging
from typing import Callable

import websockets
from websockets.asyncio.client import ClientConnection, connect

from ..format.records import (  # noqa: F401  (retimestamp: re-exported for older callers)
    DEFAULT_MAX_PAYLOAD, ENVELOPE_SIZE, AudioRecord, FrameRecord, LadderRecord, StreamHeader, retimestamp,
)

log = logging.getLogger(__name__)


class ProducerError(ConnectionError):
    """The server closed the ingest connection (or refused it); ``code`` and ``reason`` say why."""

    def __init__(self, message: str, code: int | None = None, reason: str = ""):
        super().__init__(message)
        self.code = code
        self.reason = reason


def ingest_url(url: str) -> str:
    """Accept ws(s):// and http(s):// URLs of the ingest endpoint."""
    if url.startswith("http://"):
        return "ws://" + url[len("http://"):]
    if url.startswith("https://"):
        return "wss://" + url[len("https://"):]
    if not url.startswith(("ws://", "wss://")):
        raise ValueError(f"ingest URL must start with ws://, wss://, http:// or https://, got {url!r}")
    return url


class Producer:
    def __init__(self, url: str, token: str | None, *, on_error: Callable[[dict], None] | None = None,
                 open_timeout: float = 10.0, proxy: str | bool | None = True, record: bool = False,
                 max_message_bytes: int = DEFAULT_MAX_PAYLOAD + ENVELOPE_SIZE):
        self.url = ingest_url(url)
        if record:
            self.url += ("&" if "?" in self.url else "?") + "record=1"
        self.token = token
        self.on_error = on_error or (lambda e: log.warning("server refused frame %s: %s", e.get("frame"), e.get("error")))
        self.open_timeout = open_timeout
        self.proxy = proxy
        self.max_message_bytes = max_message_bytes
        self.errors: list[dict] = []
        self.sent = 0
        self.bytes_sent = 0
        self.ws: ClientConnection | None = None
        self._reader: asyncio.Task | None = None
        self._opus = None  # send_pcm's encoder, made at its first call
        self.audio_sent = 0

    async def connect(self) -> "Producer":
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        try:
            self.ws = await connect(self.url, additional_headers=headers, compression=None, max_size=1 << 20,
                                    open_timeout=self.open_timeout, proxy=self.proxy, write_limit=1 << 20)
        except websockets.InvalidStatus as e:
            raise ProducerError(f"{self.url}: the server refused the connection: HTTP {e.response.status_code}",
                                e.response.status_code) from e
        self._reader = asyncio.get_running_loop().create_task(self._read())
        return self

    async def _read(self) -> None:
        try:
            async for msg in self.ws:
                if isinstance(msg, str):
                    try:
                        err = json.loads(msg)
                    except json.JSONDecodeError:
                        err = {"error": msg, "frame": None}
                    self.errors.append(err)
                    self.on_error(err)
        except websockets.ConnectionClosed:
            pass

    def _closed_error(self) -> ProducerError:
        rcvd = self.ws.close_code if self.ws is not None else None
        reason = self.ws.close_reason if self.ws is not None else ""
        return ProducerError(f"the server closed the ingest connection: {rcvd} {reason}".strip(), rcvd, reason or "")

    async def _send(self, data: bytes) -> None:
        if self.ws is None:
            await self.connect()
        if len(data) > self.max_message_bytes:
            raise ValueError(f"record of {len(data)} bytes exceeds the server limit of {self.max_message_bytes}")
        try:
            await self.ws.send(data)
        except websockets.ConnectionClosed as e:
            raise self._closed_error() from e
        self.sent += 1
        self.bytes_sent += len(data)

    async def send_header(self, header: StreamHeader | bytes) -> None:
        await self._send(header.to_bytes() if isinstance(header, StreamHeader) else bytes(header))

    async def send_record(self, record: FrameRecord | LadderRecord | bytes) -> None:
        """One frame: a frame record, or a ladder record of a ladder stream (object or bytes)."""
        await self._send(record.to_bytes() if isinstance(record, (FrameRecord, LadderRecord)) else bytes(record))

    async def send_audio(self, record: AudioRecord | bytes) -> None:
        """One Opus packet as an audio record (object or bytes; docs/FORMAT.md 5.4)."""
        await self._send(record.to_bytes() if isinstance(record, AudioRecord) else bytes(record))
        self.audio_sent += 1

    async def send_pcm(self, pcm, timestamp: float | None = None, bitrate: int | None = None) -> int:
        """Float32 PCM at 48 kHz ((samples,) or (samples, channels), channels 1 or 2), encoded
        to Opus and sent as it fills 20 ms packets. ``timestamp``: the capture time of the
        first sample of the first call (the frames' clock; later calls continue from it).
        Returns the packets sent. :meth:`flush_pcm` sends what is left."""
        import numpy as np

        from ..codec.audio import DEFAULT_AUDIO_BITRATE, OpusEncoder

        pcm = np.asarray(pcm, np.float32)
        if self._opus is None:
            if timestamp is None:
                raise ValueError("send_pcm: the first call needs the capture timestamp of its first sample")
            self._opus = OpusEncoder(timestamp, 1 if pcm.ndim == 1 else pcm.shape[1], bitrate or DEFAULT_AUDIO_BITRATE)
        recs = self._opus.encode(pcm)
        for r in recs:
            await self.send_audio(r)
        return len(recs)

    async def flush_pcm(self) -> int:
        """The rest of :meth:`send_pcm`'s sound (padded to a whole packet)."""
        if self._opus is None:
            return 0
        recs = self._opus.flush()
        for r in recs:
            await self.send_audio(r)
        return len(recs)

    async def wait_closed(self, timeout: float | None = None) -> tuple[int | None, str]:
        """Wait until the server closes the connection; (code, reason)."""
        if self.ws is None:
            return None, ""
        try:
            await asyncio.wait_for(self.ws.wait_closed(), timeout)
        except asyncio.TimeoutError:
            pass
        return self.ws.close_code, self.ws.close_reason or ""

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
            if self._reader is not None:
                try:
                    await asyncio.wait_for(self._reader, 5)
                except (asyncio.TimeoutError, asyncio.CancelledError):
                    self._reader.cancel()

    async def __aenter__(self) -> "Producer":
        if self.ws is None:
            await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
