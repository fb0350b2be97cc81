"""Server-side stream sources and sinks.

Sources publish frame records into a hub ``Stream`` at the stream's frame rate:

- :class:`DemoSource` -- the built-in demo: the synthetic performer encoded ONCE into the
  data-dir cache (``DATA/demo/*.t360``; the cache key is the profile, frame count, codec,
  QP, GOP, format version and the performer's source), then played like a recording.
- :class:`RecordingSource` -- any recording file served as a stream (looping or once),
  with playback controls (play / pause / step / seek).

Both play through :class:`RecordingPlayer`, which also plays a recording's renditions
(docs/FORMAT.md 6.1: the same frames in other codecs, files beside it) into alternate
streams, position by position with the same timestamps. Conventions (docs/SERVER.md):

- **Frame indices are the recording's own.** At a loop the player calls
  ``stream.restart_sequence()`` and starts again at the first record (a keyframe), so the
  frame index a viewer sees is always the frame of the file being shown (the playback UI
  can display it and seek to it); it starts over at each loop and after a seek.
- **Capture timestamps are rewritten to the send time** (``time.time()``, wall clock), so a
  viewer's "now - capture timestamp" is the real server-to-glass latency.
- **Seek** restarts from the keyframe at or before the requested frame: the records from
  that keyframe up to the frame are published at once (the decoder needs them), then
  playback continues (or stays paused there).

Sink: :class:`StreamRecorder` appends a live stream to ``DATA/recordings/`` through
``RecordingWriter`` (one write + flush per record, fsync at keyframes, index on close).
"""
from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewer_py.format.recording import RecordingError, RecordingReader, RecordingWriter, index_path
from viewer_py.format.records import (
    ENVELOPE_SIZE, FLAG_KEYFRAME, FORMAT_VERSION, StreamHeader,
)
from viewer_py.format.renditions import check_aligned, rendition_files, rendition_path

from viewer_py.transport.producer import retimestamp

from .config import ServerConfig, valid_name
from .hub import Hub, Item, OutOfOrderRecord, Stream

log = logging.getLogger("tele360.server")

# Late by less than this (a busy event loop, a starved process): send the missed frames at
# once so the stream keeps its rate; later than this: drop the schedule (no long bursts).
CATCH_UP_S = 0.25
_FRAME_HEAD = struct.Struct("<IIdH")  # index, flags, timestamp, views (prefix of FRAME_FIXED)


# ---- record helpers --------------------------------------------------------------------
@dataclass
class FrameMeta:
    """What the hub needs to know about a frame record (duck-types FrameRecord)."""

    frame_index: int
    keyframe: bool
    timestamp: float
    n_views: int


def frame_meta(data: bytes) -> FrameMeta:
    index, flags, ts, views = _FRAME_HEAD.unpack_from(data, ENVELOPE_SIZE)
    return FrameMeta(index, bool(flags & FLAG_KEYFRAME), ts, views)


# ---- playback --------------------------------------------------------------------------
class RecordingPlayer:
    """Plays a recording file (and its renditions) into hub Streams at the header's frame rate."""

    def __init__(self, stream_id: str, path: str | os.PathLike, *, source: str = "recording",
                 loop: bool = True, queue_frames: int = 90, start_paused: bool = False,
                 max_payload: int | None = None):
        kw = {"max_payload": max_payload} if max_payload else {}
        readers = {c: RecordingReader(p, **kw) for c, p in rendition_files(path).items()}
        try:
            if len(readers) > 1:
                check_aligned(readers)
        except RecordingError:
            for r in readers.values():
                r.close()
            raise
        self.reader = next(iter(readers.values()))  # the primary: positions, keyframes, state
        if len(self.reader) == 0:
            for r in readers.values():
                r.close()
            raise RecordingError(f"{path}: the recording holds no frame records")
        self.path = Path(path)
        self.header = self.reader.header
        self.stream = Stream(stream_id, self.header, source, queue_frames)
        self.stream.controls = self
        # (stream, reader) per rendition, primary first; alternates share the primary's controls
        self.outputs = [(self.stream, self.reader)]
        for c, r in list(readers.items())[1:]:
            alt = Stream(stream_id, r.header, source, queue_frames)
            alt.controls = self
            self.stream.alternates[c] = alt
            self.outputs.append((alt, r))
        self.loop = loop
        self.playing = not start_paused
        self.ended = False
        self.pos = 0  # next file position to publish
        self.shown: int | None = None  # last published file position
        self.loops = 0
        self.published = 0
        self.first_publish_at: float | None = None  # time.monotonic()
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._indices = self.reader.frame_indices.astype(np.int64)

    # ---- control API ------------------------------------------------------------------
    def control(self, action: str, frame: int | None = None) -> dict:
        if action == "play":
            if self.ended or self.pos >= len(self.reader):
                self.pos, self.ended = 0, False
                self._restart()
            self.playing = True
        elif action == "pause":
            self.playing = False
        elif action == "step":
            self.playing = False
            self._advance()
        elif action == "seek":
            if frame is None:
                raise ValueError("seek needs a frame index ('frame')")
            self.seek(int(frame))
        else:
            raise ValueError(f"unknown action {action!r}: use play, pause, step or seek")
        self._wake.set()
        return self.state()

    def seek(self, frame: int) -> None:
        """Show ``frame`` (the last frame with index <= ``frame``): publish from the keyframe
        at or before it up to it, then continue from there."""
        at_or_before = np.nonzero(self._indices <= frame)[0]
        target = int(at_or_before[-1]) if len(at_or_before) else 0
        key = self.reader.keyframe_at_or_before(target)
        self._restart()
        for p in range(key, target + 1):
            self._publish(p)
        self.pos = target + 1
        self.ended = False

    def state(self) -> dict:
        n = len(self.reader)
        return {
            "state": "ended" if self.ended else ("playing" if self.playing else "paused"),
            "position": self.shown, "frame_index": None if self.shown is None else int(self._indices[self.shown]),
            "frame_count": n, "first_frame": int(self._indices[0]), "last_frame": int(self._indices[-1]),
            "keyframes": int(len(self.reader.keyframe_positions)), "loop": self.loop, "loops": self.loops,
            "fps": self.header.fps,
        }

    # ---- playing ----------------------------------------------------------------------
    def _restart(self) -> None:
        for stream, _ in self.outputs:
            stream.restart_sequence()

    def _publish(self, position: int) -> Item:
        now = time.time()  # one timestamp for every rendition of the frame
        item = None
        for stream, reader in self.outputs:
            data = retimestamp(reader.raw_at(position), now)
            meta = frame_meta(data)
            try:
                published = stream.publish(data, meta)
            except OutOfOrderRecord:
                # A recording whose frame numbers start over (e.g. joined files): resync viewers.
                stream.restart_sequence()
                published = stream.publish(data, meta)
            item = item or published
        self.shown = position
        self.published += 1
        if self.first_publish_at is None:
            self.first_publish_at = time.monotonic()
        return item

    def _advance(self) -> bool:
        """Publish the next record (wrapping at the end when looping). False at the end."""
        if self.pos >= len(self.reader):
            if not self.loop:
                self.ended, self.playing = True, False
                return False
            self.pos = 0
            self.loops += 1
            self._restart()
        self._publish(self.pos)
        self.pos += 1
        return True

    async def run(self) -> None:
        period = 1.0 / self.header.fps
        next_t = time.monotonic()
        while True:
            if not self.playing:
                self._wake.clear()
                await self._wake.wait()
                next_t = time.monotonic()
                continue
            delay = next_t - time.monotonic()
            if delay > 0:
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), delay)
                    continue  # a control action came in: re-evaluate
                except asyncio.TimeoutError:
                    pass
            if not self._advance():
                continue
            next_t += period
            if time.monotonic() - next_t > CATCH_UP_S:
                next_t = time.monotonic()  # a long stall: start the schedule over instead of bursting

    def start(self) -> asyncio.Task:
        self._task = asyncio.get_running_loop().create_task(self.run(), name=f"player:{self.stream.id}")
        return self._task

    async def stop(self) -> None:
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass
        for _, reader in self.outputs:
            reader.close()


class Source:
    """A stream the server produces itself. ``ready`` is set once its stream is in the hub."""

    kind = "source"

    def __init__(self, stream_id: str):
        self.id = stream_id
        self.state = "starting"  # starting | preparing | ready | failed
        self.error: str | None = None
        self.progress = 0.0
        self.player: RecordingPlayer | None = None
        self.ready = asyncio.Event()
        self.info: dict = {}
        self.t0 = time.monotonic()

    async def start(self, hub: Hub) -> None:
        raise NotImplementedError

    def _go_live(self, hub: Hub, player: RecordingPlayer) -> None:
        self.player = player
        hub.add(player.stream)
        player.start()
        self.state = "ready"
        self.info["ready_s"] = round(time.monotonic() - self.t0, 3)
        self.ready.set()

    async def stop(self) -> None:
        if self.player:
            await self.player.stop()

    def describe(self) -> dict:
        d = {"state": self.state, "progress": round(self.progress, 3), **self.info}
        if self.error:
            d["error"] = self.error
        if self.player and self.player.first_publish_at is not None:
            d["first_frame_published_s"] = round(self.player.first_publish_at - self.t0, 3)
        return d


class RecordingSource(Source):
    kind = "recording"

    def __init__(self, stream_id: str, path: Path, config: ServerConfig, start_paused: bool = False):
        super().__init__(stream_id)
        self.path = Path(path)
        self.config = config
        self.start_paused = start_paused
        self.info["file"] = self.path.name

    async def start(self, hub: Hub) -> None:
        try:
            player = RecordingPlayer(self.id, self.path, source="recording", loop=self.config.loop_recordings,
                                     queue_frames=self.config.queue_frames, start_paused=self.start_paused,
                                     max_payload=self.config.max_record_bytes)
        except Exception as e:
            self.state, self.error = "failed", str(e)
            log.error("recording source failed", extra={"kv": {"stream": self.id, "error": str(e)}})
            raise
        self._go_live(hub, player)
        log.info("recording source ready", extra={"kv": {
            "stream": self.id, "file": str(self.path), "frames": len(player.reader), "fps": player.header.fps,
            "loop": player.loop, "ready_s": self.info["ready_s"]}})


# ---- the demo --------------------------------------------------------------------------
def demo_cache_key(config: ServerConfig) -> tuple[str, dict]:
    from viewer_py.synth import performer
    from viewer_py.synth.profiles import get_profile

    prof = get_profile(config.demo_profile)
    try:
        perf_src = hashlib.sha256(Path(performer.__file__).read_bytes()).hexdigest()[:16]
    except OSError:
        perf_src = "unknown"
    key = {
        "format_version": FORMAT_VERSION, "profile": config.demo_profile,
        "views": prof.views, "width": prof.width, "height": prof.height, "fps": prof.fps,
        "frames": config.demo_frames, "codec": "+".join(config.demo_codecs), "qp": config.demo_qp, "gop": config.demo_gop,
        "performer": perf_src,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    name = f"demo-{config.demo_profile}-{config.demo_frames}f-{'+'.join(config.demo_codecs)}-qp{config.demo_qp}-v{FORMAT_VERSION}-{digest}"
    return name, key


class EncodeCancelled(Exception):
    """The server stopped while the demo was being encoded."""


def ensure_demo_recording(config: ServerConfig, on_progress=None, cancel: threading.Event | None = None,
                          on_headers=None) -> tuple[Path, dict]:
    """The cached demo recording (its primary file; the other renditions lie beside it),
    encoding it first if needed. Runs in a worker thread; setting ``cancel`` stops an
    encode between frames (raising EncodeCancelled).

    The encode goes to temporary names and is renamed into place only when complete
    (renditions and indexes first, the primary file last), so a killed encode never leaves
    a broken cache entry."""
    from viewer_py.codec.renditions import RenditionEncoder
    from viewer_py.synth.performer import SyntheticPerformer

    if cancel is not None and cancel.is_set():  # the server stopped before the encode began
        raise EncodeCancelled("demo encode cancelled before it started")
    name, key = demo_cache_key(config)
    cache = config.cache_dir
    final = cache / f"{name}.t360"
    codecs = config.demo_codecs
    finals = [final] + [rendition_path(final, c) for c in codecs[1:]]
    if all(f.is_file() for f in finals):
        try:
            readers = [RecordingReader(f) for f in finals]
            try:
                ok = all(len(r) == config.demo_frames and r.report.clean for r in readers)
            finally:
                for r in readers:
                    r.close()
            if ok:
                log.info("demo cache hit", extra={"kv": {"file": str(final), "frames": config.demo_frames,
                                                         "renditions": ",".join(codecs)}})
                return final, {"cache": "hit", "file": final.name, "renditions": codecs}
            log.warning("demo cache entry incomplete: re-encoding", extra={"kv": {"file": str(final)}})
        except RecordingError as e:
            log.warning("demo cache entry unreadable: re-encoding", extra={"kv": {"file": str(final), "error": str(e)}})
    cache.mkdir(parents=True, exist_ok=True)
    tmps = [cache / f".{f.name[:-len('.t360')]}.{os.getpid()}.tmp.t360" for f in finals]
    for p in tmps + [index_path(t) for t in tmps]:
        p.unlink(missing_ok=True)
    performer = SyntheticPerformer(config.demo_profile)
    prof = performer.profile
    n = config.demo_frames
    log.info("demo encode start", extra={"kv": {
        "profile": config.demo_profile, "views": prof.views, "tile": f"{prof.width}x{prof.height}", "frames": n,
        "codec": ",".join(codecs), "qp": config.demo_qp, "cache": str(final)}})
    bar = None
    if config.progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=n, unit="frame", desc="encoding demo", leave=False)
        except ImportError:
            bar = None
    t0 = time.perf_counter()
    enc = RenditionEncoder(prof.views, prof.width, prof.height, prof.fps, codecs=codecs, qp=config.demo_qp,
                           gop=config.demo_gop, profile=config.demo_profile)
    if on_headers:
        on_headers(list(enc.headers.values()))  # viewers can pick a rendition while this runs
    writers = [RecordingWriter(t, enc.headers[c], fsync_keyframes=False) for t, c in zip(tmps, codecs)]
    last_logged = -1
    try:
        for i in range(n):
            if cancel is not None and cancel.is_set():
                raise EncodeCancelled(f"demo encode cancelled after {i} of {n} frames")
            for w, recs in zip(writers, enc.encode(performer.frame(i)).values()):
                for rec in recs:
                    w.append(rec)
            if bar is not None:
                bar.update(1)
            pct = (i + 1) * 100 // n
            if on_progress:
                on_progress((i + 1) / n)
            if pct // 10 != last_logged and (pct % 10 == 0):
                last_logged = pct // 10
                log.info("demo encode progress", extra={"kv": {
                    "frames_done": i + 1, "frames": n, "percent": pct,
                    "elapsed_s": round(time.perf_counter() - t0, 1)}})
        for w, recs in zip(writers, enc.flush().values()):
            for rec in recs:
                w.append(rec)
        for w in writers:
            w.close()
    except BaseException:
        for w in writers:
            w.close()
        for p in tmps + [index_path(t) for t in tmps]:
            p.unlink(missing_ok=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    # Indexes first, then the data, the primary last: a crash on the way leaves no final
    # primary .t360, or one whose renditions are all in place.
    for t, f in reversed(list(zip(tmps, finals))):
        os.replace(index_path(t), index_path(f))
        os.replace(t, f)
    secs = time.perf_counter() - t0
    log.info("demo encode done", extra={"kv": {"file": str(final), "frames": n, "seconds": round(secs, 2),
                                               "fps": round(n / secs, 2), "renditions": ",".join(codecs),
                                               "bytes": sum(f.stat().st_size for f in finals)}})
    return final, {"cache": "miss", "file": final.name, "encode_s": round(secs, 2), "renditions": codecs}


class DemoSource(Source):
    kind = "demo"

    def __init__(self, config: ServerConfig, stream_id: str = "demo"):
        super().__init__(stream_id)
        self.config = config
        self._cancel = threading.Event()
        self.planned_headers: list[StreamHeader] = []  # the renditions' headers, once the encode starts

    async def stop(self) -> None:
        self._cancel.set()  # an encode still running stops at the next frame
        await super().stop()

    def _progress(self, frac: float) -> None:
        self.progress = frac

    def _planned(self, headers: list[StreamHeader]) -> None:
        self.planned_headers = headers

    async def start(self, hub: Hub) -> None:
        self.state = "preparing"
        try:
            path, info = await asyncio.to_thread(ensure_demo_recording, self.config, self._progress, self._cancel,
                                                 self._planned)
            self.progress = 1.0
            self.info.update(info)
            player = RecordingPlayer(self.id, path, source="demo", loop=True, queue_frames=self.config.queue_frames)
        except EncodeCancelled as e:
            self.state, self.error = "failed", str(e)
            log.info("demo encode cancelled", extra={"kv": {"stream": self.id}})
            self.ready.set()
            return
        except Exception as e:
            self.state, self.error = "failed", f"{type(e).__name__}: {e}"
            log.exception("demo source failed", extra={"kv": {"stream": self.id}})
            self.ready.set()  # waiters must not hang: they find the error
            return
        self._go_live(hub, player)
        log.info("demo source ready", extra={"kv": {"stream": self.id, "cache": info["cache"], "ready_s": self.info["ready_s"],
                                                    "codec": player.header.codec, "frames": len(player.reader)}})


# ---- recording a live stream -------------------------------------------------------------
def recording_name(stream_id: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{stream_id[:40]}-{stamp}"


class StreamRecorder:
    """A hub listener appending a live stream to ``DATA/recordings/NAME.t360``.

    A new file is started when the header changes or frame numbers start over (a
    producer reconnect), so every file is one self-consistent sequence. The file starts
    at a keyframe (frames before the first keyframe would not decode)."""

    def __init__(self, stream: Stream, folder: Path, max_payload: int):
        self.stream = stream
        self.folder = Path(folder)
        self.max_payload = max_payload
        self.writer: RecordingWriter | None = None
        self.files: list[Path] = []
        self.last_index: int | None = None
        self.frames = 0
        self.errors = 0
        self.closed = False
        stream.listeners.append(self)

    def _open(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        base = recording_name(self.stream.id)
        path = self.folder / f"{base}.t360"
        k = 1
        while path.exists():
            k += 1
            path = self.folder / f"{base}-{k}.t360"
        self.writer = RecordingWriter(path, self.stream.header, fsync_keyframes=True, max_payload=self.max_payload)
        self.files.append(path)
        log.info("recording started", extra={"kv": {"stream": self.stream.id, "file": str(path)}})

    def _close_writer(self) -> None:
        if self.writer is not None:
            path = self.writer.path
            n = len(self.writer)
            self.writer.close()
            self.writer = None
            log.info("recording closed", extra={"kv": {"stream": self.stream.id, "file": str(path), "frames": n}})

    def __call__(self, item: Item) -> None:
        if self.closed:
            return
        try:
            if item.kind == "header":
                self._close_writer()
                self.last_index = None
                return
            if self.last_index is not None and item.frame_index <= self.last_index:
                self._close_writer()  # frame numbers started over: a new sequence, a new file
            if self.writer is None:
                if not item.keyframe:
                    return
                self._open()
            self.writer.append(item.data)
            self.last_index = item.frame_index
            self.frames += 1
        except Exception as e:  # noqa: BLE001 - a full disk must not take the stream down
            self.errors += 1
            log.error("recording write failed", extra={"kv": {"stream": self.stream.id, "error": str(e)}})
            self._close_writer()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._close_writer()
        try:
            self.stream.listeners.remove(self)
        except ValueError:
            pass

    def describe(self) -> dict:
        return {"files": [p.name for p in self.files], "frames": self.frames, "errors": self.errors,
                "active": self.writer is not None}


def list_recordings(folder: Path) -> list[dict]:
    out = []
    if not folder.is_dir():
        return out
    for p in sorted(folder.glob("*.t360")):
        if not valid_name(p.stem):
            continue
        st = p.stat()
        out.append({"name": p.stem, "bytes": st.st_size, "modified": st.st_mtime})
    return out


def recording_path(folder: Path, name: str) -> Path:
    """The file of recording ``name`` inside ``folder``; refuses names that could escape it."""
    if not valid_name(name):
        raise ValueError(f"invalid recording name {name!r}: use 1-64 characters of A-Z a-z 0-9 _ -")
    p = (Path(folder) / f"{name}.t360").resolve()
    if p.parent != Path(folder).resolve():
        raise ValueError(f"invalid recording name {name!r}")
    return p


async def find_stream(hub: Hub, sources: dict, stream_id: str, wait_s: float = 300.0) -> Stream | None:
    """The hub stream ``stream_id``; if a source is still preparing it (the demo's first
    encode), wait for it up to ``wait_s``. None when there is no such stream."""
    s = hub.get(stream_id)
    if s is not None:
        return s
    src = sources.get(stream_id)
    if src is None or src.state == "failed":
        return None
    try:
        await asyncio.wait_for(src.ready.wait(), wait_s)
    except asyncio.TimeoutError:
        return None
    return hub.get(stream_id)


__all__ = [
    "DemoSource", "RecordingPlayer", "RecordingSource", "Source", "StreamRecorder", "demo_cache_key",
    "ensure_demo_recording", "find_stream", "frame_meta", "list_recordings", "recording_path", "retimestamp", "StreamHeader",
]
