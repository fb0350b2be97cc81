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
import queue
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewer_py.format.recording import RecordingError, RecordingReader, RecordingWriter, index_path
from viewer_py.format.records import (
    ENVELOPE_SIZE, FLAG_KEYFRAME, FORMAT_VERSION, RecordError, StreamHeader, retimestamp, verify_frame,
)
from viewer_py.format.renditions import check_aligned, rendition_files, rendition_path

from .background import spawn
from .config import ServerConfig, valid_name
from .hub import Hub, Item, OutOfOrderRecord, Stream
from .limits import LogLimiter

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
MAX_DAMAGED_LISTED = 20  # damaged records listed in the API (all are counted)
MAX_TASK_RESTARTS = 10  # a player task that fails this often stays failed


class RecordingPlayer:
    """Plays a recording file and its renditions into hub Streams at the header's frame rate.

    File reads and record checks run in worker threads (``asyncio.to_thread``), never on the
    event loop. Every stored record of every rendition is verified (envelope, CRC, payload)
    before it is re-stamped: a damaged record is skipped (that rendition's viewers resume at
    the next keyframe), counted and listed in :meth:`state`, and logged (rate-limited).
    ``readers`` (codec -> reader, primary first) may be shared with other players of the same
    file (per-viewer cursors, server/playback.py): reads are positional, and only the player
    that opened them closes them."""

    def __init__(self, stream_id: str, path: str | os.PathLike, *, source: str = "recording",
                 loop: bool = True, queue_frames: int = 90, start_paused: bool = False,
                 max_payload: int | None = None, readers: dict[str, RecordingReader] | None = None):
        kw = {"max_payload": max_payload} if max_payload else {}
        self.owns_reader = readers is None
        if readers is None:
            readers = {}
            try:
                for c, f in rendition_files(path).items():
                    readers[c] = RecordingReader(f, **kw)
                if len(readers) > 1:
                    check_aligned(readers)
            except RecordingError:
                self._close(readers)
                raise
        self.readers = readers
        self.reader = next(iter(readers.values()))  # the primary: positions, keyframes, state
        if len(self.reader) == 0:
            if self.owns_reader:
                self._close(readers)
            raise RecordingError(f"{path}: the recording holds no frame records")
        self.path = Path(path)
        self.header = self.reader.header
        self.stream = Stream(stream_id, self.header, source, queue_frames)
        self.stream.controls = self
        # (stream, reader, file) per rendition, primary first; alternates share the primary's controls
        self.outputs = [(self.stream, self.reader, self.path)]
        for c, r in list(readers.items())[1:]:
            alt = Stream(stream_id, r.header, source, queue_frames)
            alt.controls = self
            self.stream.alternates[c] = alt
            self.outputs.append((alt, r, rendition_path(path, c)))
        self.loop = loop
        self.playing = not start_paused
        self.ended = False
        self.pos = 0  # next file position to publish
        self.shown: int | None = None  # last published file position
        self.loops = 0
        self.published = 0
        self.first_publish_at: float | None = None  # time.monotonic()
        self.damaged_count = 0
        self.damaged: list[dict] = []  # the last MAX_DAMAGED_LISTED: {position, offset, error}
        self.error: str | None = None  # the last failure of the playing task
        self.restarts = 0
        self.sessions = None  # per-viewer cursors (server/playback.py SessionRegistry), on shared players
        self._wake = asyncio.Event()
        self._lock = asyncio.Lock()  # one read-and-publish at a time (the task, control actions)
        self._task: asyncio.Task | None = None
        self._stopped = False
        self._log = LogLimiter(log)
        self._indices = self.reader.frame_indices.astype(np.int64)

    # ---- control API ------------------------------------------------------------------
    async def control(self, action: str, frame: int | None = None) -> dict:
        async with self._lock:
            if action == "play":
                if self.ended or self.pos >= len(self.reader):
                    self.pos, self.ended = 0, False
                    self._restart()
                self.playing = True
            elif action == "pause":
                self.playing = False
            elif action == "step":
                self.playing = False
                await self._advance()
            elif action == "seek":
                if frame is None:
                    raise ValueError("seek needs a frame index ('frame')")
                await self.seek(int(frame))
            else:
                raise ValueError(f"unknown action {action!r}: use play, pause, step or seek")
        self._wake.set()
        return self.state()

    async def seek(self, frame: int) -> None:
        """Show ``frame`` (the last frame with index <= ``frame``): publish from the keyframe
        at or before it up to it, then continue from there. (Caller holds the lock.) A GOP
        longer than the stream's queue would overflow every viewer: the keyframe is shown."""
        at_or_before = np.nonzero(self._indices <= frame)[0]
        target = int(at_or_before[-1]) if len(at_or_before) else 0
        key = self.reader.keyframe_at_or_before(target)
        if target - key + 1 > self.stream.queue_frames:
            target = key
        self._restart()
        for entry in await asyncio.to_thread(self._load, range(key, target + 1)):
            self._publish(entry)
        self.pos = target + 1
        self.ended = False

    def state(self) -> dict:
        n = len(self.reader)
        if self.error is not None and self.restarts > MAX_TASK_RESTARTS:
            state = "failed"
        else:
            state = "ended" if self.ended else ("playing" if self.playing else "paused")
        d = {
            "state": state,
            "position": self.shown, "frame_index": None if self.shown is None else int(self._indices[self.shown]),
            "frame_count": n, "first_frame": int(self._indices[0]), "last_frame": int(self._indices[-1]),
            "keyframes": int(len(self.reader.keyframe_positions)), "loop": self.loop, "loops": self.loops,
            "fps": self.header.fps, "damaged_records": self.damaged_count,
        }
        if self.damaged:
            d["damaged"] = list(self.damaged)
        if self.error is not None:
            d["error"] = self.error
            d["restarts"] = self.restarts
        return d

    # ---- playing ----------------------------------------------------------------------
    def _load(self, positions) -> list[tuple[int, list[tuple[bytes | None, FrameMeta | Exception]]]]:
        """Worker thread: read, verify and re-stamp the records at ``positions``, in every
        rendition (one timestamp for all renditions of a frame): (position, [(data, meta) or
        (None, error) per output])."""
        out = []
        now = time.time()
        for p in positions:
            recs = []
            for _, reader, _ in self.outputs:
                try:
                    raw = reader.raw_at(p)
                    rec = verify_frame(raw, reader.max_payload)
                    data = retimestamp(raw, now, verify=False)  # (verify_frame checked the CRC)
                    recs.append((data, FrameMeta(rec.frame_index, rec.keyframe, now, rec.n_views)))
                except (RecordError, OSError) as e:
                    recs.append((None, e))
            out.append((p, recs))
        return out

    def _restart(self) -> None:
        for stream, _, _ in self.outputs:
            stream.restart_sequence()

    def _publish(self, entry) -> Item | None:
        """Publish one loaded position in every rendition; the primary's item (None when
        the primary's record was damaged)."""
        position, recs = entry
        first = None
        for (stream, reader, path), (data, meta) in zip(self.outputs, recs):
            if data is not None:
                try:
                    try:
                        item = stream.publish(data, meta)
                    except OutOfOrderRecord:
                        # A recording whose frame numbers start over (e.g. joined files): resync viewers.
                        stream.restart_sequence()
                        item = stream.publish(data, meta)
                except ValueError as e:  # a view count other than the header's
                    meta = e
                else:
                    if stream is self.stream:
                        first = item
                        self.shown = position
                        self.published += 1
                        if self.first_publish_at is None:
                            self.first_publish_at = time.monotonic()
                    continue
            self._damaged(position, meta, stream, reader, path)
        return first

    def _damaged(self, position: int, err: Exception, stream: Stream, reader: RecordingReader, path: Path) -> None:
        """Skip a damaged record of one rendition: count and list it, log it, and resume that
        rendition's viewers at the next keyframe (a P-frame after a missing one would decode
        to garbage)."""
        self.damaged_count += 1
        offset = int(reader.index[position]["offset"])
        d = {"position": position, "offset": offset, "error": f"{type(err).__name__}: {err}"}
        if stream is not self.stream:
            d["codec"] = stream.header.codec
        self.damaged.append(d)
        del self.damaged[:-MAX_DAMAGED_LISTED]
        stream.restart_sequence()
        self._log(logging.WARNING, f"damaged:{path}", "recording: damaged record skipped", {
            "stream": self.stream.id, "file": path.name, "position": position, "offset": offset,
            "kind": type(err).__name__, "error": str(err), "damaged_records": self.damaged_count})

    async def _advance(self) -> bool:
        """Publish the next record (wrapping at the end when looping). False at the end.
        (Caller holds the lock.)"""
        if self.pos >= len(self.reader):
            if not self.loop:
                self.ended, self.playing = True, False
                return False
            self.pos = 0
            self.loops += 1
            self._restart()
        position = self.pos
        self.pos += 1  # past it even if it turns out damaged
        (entry,) = await asyncio.to_thread(self._load, (position,))
        self._publish(entry)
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
            async with self._lock:
                advanced = await self._advance()
            if not advanced:
                continue
            next_t += period
            if time.monotonic() - next_t > CATCH_UP_S:
                next_t = time.monotonic()  # a long stall: start the schedule over instead of bursting

    def _failed(self, exc: BaseException) -> None:
        """The playing task died (spawn logged it): report it in the API and play on."""
        self.error = f"{type(exc).__name__}: {exc}"
        self.restarts += 1
        if not self._stopped and self.restarts <= MAX_TASK_RESTARTS:
            self.start()

    def start(self) -> asyncio.Task:
        self._task = spawn(self.run(), name=f"player:{self.stream.id}", on_error=self._failed)
        return self._task

    async def stop(self) -> None:
        self._stopped = True
        if self.sessions is not None:
            await self.sessions.close_all()
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass
        if self.owns_reader:
            self._close(self.readers)

    @staticmethod
    def _close(readers: dict[str, RecordingReader]) -> None:
        for r in readers.values():
            r.close()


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
        from .playback import SessionRegistry

        cfg = getattr(self, "config", None)
        player.sessions = SessionRegistry(player, getattr(cfg, "max_viewers_per_stream", 64),
                                          getattr(cfg, "session_control_rate", 10.0))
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
        if self.player and self.player.error is not None:
            d["playback_error"] = self.player.error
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
            # Opening may rebuild the index (a scan of the whole file): a worker thread.
            player = await asyncio.to_thread(
                RecordingPlayer, self.id, self.path, source="recording", loop=self.config.loop_recordings,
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
            player = await asyncio.to_thread(RecordingPlayer, self.id, path, source="demo", loop=True,
                                             queue_frames=self.config.queue_frames)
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


class Syncer:
    """fsync off the event loop: one thread per recorder, syncing a dup of the file's
    descriptor (so closing the file on the loop never races the sync). Requests coalesce:
    at most one sync waits at a time."""

    def __init__(self, name: str):
        self._q: queue.Queue = queue.Queue()
        self._pending: set[int] = set()
        self._lock = threading.Lock()
        self.syncs = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name=f"fsync-{name}", daemon=True)
        self._thread.start()

    def sync(self, fd: int) -> None:
        with self._lock:
            if fd in self._pending:
                return
            self._pending.add(fd)
        self._q.put(("sync", fd))

    def release(self, fd: int) -> None:
        """A last sync, then close ``fd`` (the dup)."""
        self._q.put(("close", fd))

    def stop(self, wait: float = 0.0) -> None:
        self._q.put(("stop", -1))
        if wait:
            self._thread.join(wait)

    def _run(self) -> None:
        while True:
            op, fd = self._q.get()
            if op == "stop":
                return
            with self._lock:
                self._pending.discard(fd)
            try:
                os.fsync(fd)
                self.syncs += 1
            except OSError as e:
                self.errors += 1
                log.error("recording fsync failed", extra={"kv": {"error": str(e)}})
            if op == "close":
                os.close(fd)


class StreamRecorder:
    """A hub listener appending a live stream to ``DATA/recordings/NAME.t360``.

    A new file is started when the header changes or frame numbers start over (a
    producer reconnect), so every file is one self-consistent sequence. The file starts
    at a keyframe (frames before the first keyframe would not decode).

    Each record is written and flushed before the hub sends it on (a write into the page
    cache: a process killed right after loses nothing a viewer got). The slow part, the
    fsync at keyframes and at the end of a file, runs in a :class:`Syncer` thread, never on
    the event loop (durability against a power cut lags by at most one GOP)."""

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
        self._sync = Syncer(stream.id)
        self._fd: int | None = None  # dup of the open file's descriptor, for the Syncer
        stream.listeners.append(self)

    def _open(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        base = recording_name(self.stream.id)
        path = self.folder / f"{base}.t360"
        k = 1
        while path.exists():
            k += 1
            path = self.folder / f"{base}-{k}.t360"
        self.writer = RecordingWriter(path, self.stream.header, fsync_keyframes=False, max_payload=self.max_payload)
        self._fd = os.dup(self.writer.fileno())
        self.files.append(path)
        log.info("recording started", extra={"kv": {"stream": self.stream.id, "file": str(path)}})

    def _close_writer(self) -> None:
        if self.writer is not None:
            path = self.writer.path
            n = len(self.writer)
            try:
                self.writer.close(sync=False)  # flush + index; the Syncer does the fsync
            finally:
                self.writer = None
                if self._fd is not None:
                    self._sync.release(self._fd)
                    self._fd = None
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
            if item.keyframe:
                self._sync.sync(self._fd)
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
        self._sync.stop()
        try:
            self.stream.listeners.remove(self)
        except ValueError:
            pass

    def join(self, timeout: float = 5.0) -> None:
        """Wait for the last fsync (server shutdown)."""
        self._sync._thread.join(timeout)

    def describe(self) -> dict:
        return {"files": [p.name for p in self.files], "frames": self.frames, "errors": self.errors,
                "active": self.writer is not None}


def list_recordings(folder: Path) -> list[dict]:
    out = []
    if not folder.is_dir():
        return out
    for p in sorted(folder.glob("*.t360")):
        if not valid_name(p.stem) or p.is_symlink():
            continue
        st = p.stat()
        out.append({"name": p.stem, "bytes": st.st_size, "modified": st.st_mtime})
    return out


def recording_path(folder: Path, name: str) -> Path:
    """The file of recording ``name`` inside ``folder``; refuses names that could escape it."""
    if not valid_name(name):
        raise ValueError(f"invalid recording name {name!r}: use 1-64 characters of A-Z a-z 0-9 _ -")
    link = Path(folder) / f"{name}.t360"
    if link.is_symlink():  # could point anywhere: never served
        raise ValueError(f"recording {name} is a symbolic link: only regular files in the recordings folder are served")
    p = link.resolve()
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
