"""The recording player: plays a recording file and its renditions into hub Streams at the
header's frame rate (docs/SERVER.md "Playback").

Conventions:

- **Frame indices are the recording's own.** At a loop the player calls
  ``stream.restart_sequence()`` and starts again at the first record (a keyframe), so the
  frame index a viewer sees is always the frame of the file being shown (the playback UI
  can display it and seek to it); it starts over at each loop and after a seek.
- **Capture timestamps are rewritten to the send time** (``time.time()``, wall clock), so a
  viewer's "now - capture timestamp" is the real server-to-glass latency: the stored
  timestamp plus one offset (send time - stored time) that moves only when the sends drift
  from it by more than 40 ms (a stall, a loop, a seek, a pause; ``SteadyShift``), so that the
  frames and their sound, re-stamped with the same offset, keep their exact distance.
- **Seek** restarts from the keyframe at or before the requested frame: the records from
  that keyframe up to the frame are published at once (the decoder needs them), then
  playback continues (or stays paused there).
- **Audio** (docs/AUDIO.md): the audio records stored before frame ``p`` are published with
  it, their timestamps moved by as much as the frame's (so both stay on one clock): pause
  stops both, a seek resumes the sound at the frame shown (the audio of the GOP's earlier
  frames, published only for the decoder, is not sent), a loop starts it over.
- **Per-viewer cursors**: ``player.fork()`` is a player of the same file, sharing its
  readers, feeding a private stream; the shared player's ``sessions`` (server/playback.py)
  holds them. A cursor caches no GOP, and reads only while it has viewers, only the
  renditions they watch (:meth:`RecordingPlayer.fork`).
"""
from __future__ import annotations

import asyncio
import functools
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from viewer_py.codec.audio import SteadyShift
from viewer_py.format.recording import RecordingError, RecordingReader
from viewer_py.format.records import RecordError, RecordMeta, peek, retimestamp, shift_timestamp, verify_frame
from viewer_py.format.renditions import check_aligned, rendition_files, rendition_path

from ..background import spawn
from ..hub import Item, OutOfOrderRecord, Stream
from ..limits import LogLimiter
from ..playback import SessionRegistry

log = logging.getLogger("tele360.server")

# Late by less than this (a busy event loop, a starved process): send the missed frames at
# once so the stream keeps its rate; later than this: drop the schedule (no long bursts).
CATCH_UP_S = 0.25

MAX_DAMAGED_LISTED = 20  # damaged records listed in the API (all are counted)
MAX_TASK_RESTARTS = 10  # a player task that fails this often stays failed


CURSOR_READ_THREADS = 2  # worker threads reading for all per-viewer cursors of the process


@functools.lru_cache(maxsize=1)
def cursor_reads() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(CURSOR_READ_THREADS, thread_name_prefix="cursor-read")


class RecordingPlayer:
    """Plays a recording file and its renditions into hub Streams at the header's frame rate.

    File reads and record checks run in worker threads (:meth:`_read`), never on the
    event loop. Every stored record of every rendition is verified (envelope, CRC, payload)
    before it is re-stamped: a damaged record is skipped (that rendition's viewers resume at
    the next keyframe), counted and listed in :meth:`state`, and logged (rate-limited).
    ``readers`` (codec -> reader, primary first) may be shared with other players of the same
    file (per-viewer cursors, server/playback.py): reads are positional, and only the player
    that opened them closes them.

    ``max_sessions`` > 0 gives the player per-viewer cursors (``sessions``, at most that many,
    ``sessions_per_client`` per client address, each controllable ``session_rate`` times a
    second, kept ``session_linger_s`` after their last viewer); a cursor (:meth:`fork`) has none."""

    def __init__(self, stream_id: str, path: str | os.PathLike, *, source: str = "recording",
                 loop: bool = True, queue_frames: int = 90, start_paused: bool = False,
                 max_payload: int | None = None, readers: dict[str, RecordingReader] | None = None,
                 max_sessions: int = 0, session_rate: float = 10.0, sessions_per_client: int | None = None,
                 session_linger_s: float | None = None):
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
        # per-viewer cursors (server/playback.py), on shared players only
        self.sessions = SessionRegistry(self, max_sessions, session_rate, sessions_per_client,
                                        session_linger_s) if max_sessions > 0 else None
        self.watched = True  # has viewers (cursors: viewer_joined / viewers_gone); shared players always are
        # the task waits for a viewer or a control action, reading nothing (a cursor without
        # viewers): what an observer (the stats, a test) can rely on, unlike the lock's state
        self.parked = False
        self._stale = False  # a cursor's new viewer needs the GOP up to the shown frame published again
        self._forks = 0
        self._wake = asyncio.Event()
        self._lock = asyncio.Lock()  # one read-and-publish at a time (the task, control actions)
        self._task: asyncio.Task | None = None
        self._stopped = False
        self._log = LogLimiter(log)
        # send time - stored time, the same for a frame and its sound, moved only when playback
        # drifts from it by more than 40 ms (codec/audio.py)
        self._shift = SteadyShift()
        self._load_index()

    def _load_index(self) -> None:
        """What the player reads of the primary's index (again after the reader rebuilt it:
        reader.index_report.generation counts rebuilds)."""
        self._generation = self.reader.index_report.generation
        self._indices = self.reader.frame_indices.astype(np.int64)
        # Positions right after damaged bytes a scan skipped: a P-frame there lacks its reference.
        self._after_gaps = {int(p) for p in self.reader.positions_after_gaps}

    def _index_changed(self) -> None:
        """The reader rebuilt its index while playing (the file changed under it): positions
        before and after are not comparable, so resume at a keyframe."""
        if self.reader.index_report.generation != self._generation:
            self._load_index()
            self.pos = min(self.pos, len(self.reader))
            self._restart()

    def fork(self) -> "RecordingPlayer":
        """A player of the same file (sharing its readers) for one viewer's own cursor: it
        feeds a private stream, not in the hub, with a server-decoder key of its own. What it
        costs (docs/SECURITY.md "Playback sessions"): it reads only while it has viewers
        (:meth:`viewer_joined`, :meth:`viewers_gone`), only the renditions they watch, and
        its streams cache no GOP: a joining viewer gets the GOP up to the shown frame read
        anew from the file."""
        self._forks += 1
        player = RecordingPlayer(self.stream.id, self.path, source=self.stream.source, loop=self.loop,
                                 queue_frames=self.stream.queue_frames, readers=self.readers)
        player._indices = self._indices  # (one copy of the frame index per file, not per cursor)
        player.stream.private = True  # not in the hub: its decoder (if any) watches this flag
        # (a counter, not the session id: the id is a credential, and decoder keys are shown)
        player.stream.decoder_key = f"{self.stream.id}/session/{self._forks}"
        for stream, _, _ in player.outputs:
            stream.cache_gop = False
        player.watched = False
        return player

    def viewer_joined(self) -> None:
        """A viewer is joining this cursor: play on (from where it was), publishing the GOP
        up to the shown frame first, since the streams cache none."""
        self.watched = True
        self._stale = True
        self._wake.set()

    def viewers_gone(self) -> None:
        """The cursor's last viewer left: read nothing until the next one joins (the
        position stays)."""
        self.watched = False
        self._wake.set()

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
        """Show ``frame`` (the last frame with index <= ``frame``), then continue from there.
        (Caller holds the lock.)"""
        at_or_before = np.nonzero(self._indices <= frame)[0]
        await self._show(int(at_or_before[-1]) if len(at_or_before) else 0)
        self.ended = False

    async def _show(self, target: int) -> None:
        """Publish from the keyframe at or before position ``target`` up to it (the decoder
        needs them all), and continue after it. A GOP longer than the stream's queue would
        overflow every viewer: the keyframe is shown. (Caller holds the lock.)"""
        key = self.reader.keyframe_at_or_before(target)
        if target - key + 1 > self.stream.queue_frames:
            target = key
        self._restart()
        entries = await self._read(range(key, target + 1))
        for entry in entries:
            self._publish(entry, audio=entry is entries[-1])  # (sound from the frame shown on)
        self.pos = target + 1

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
            "index": self.reader.index_report.to_json(),
        }
        if self.damaged:
            d["damaged"] = list(self.damaged)
        if self.error is not None:
            d["error"] = self.error
            d["restarts"] = self.restarts
        return d

    # ---- playing ----------------------------------------------------------------------
    def _load(self, positions, wanted: set[int] | None = None
              ) -> list[tuple[int, list[tuple[bytes | None, RecordMeta | Exception | None]], list[list[bytes]]]]:
        """Worker thread: read, verify and re-stamp the records at ``positions``, in every
        rendition (or those in ``wanted``, output indices; one timestamp for all renditions
        of a frame): (position, [(data, meta), (None, error) when damaged, or (None, None)
        when not wanted, per output], [the audio records stored before it, re-stamped by
        as much as the frame, per output])."""
        out = []
        now = time.time()
        for p in positions:
            recs, audios = [], []
            shift = None  # (one for every rendition of the frame: they share its stored timestamp)
            for i, (_, reader, _) in enumerate(self.outputs):
                audio: list[bytes] = []
                audios.append(audio)
                if wanted is not None and i not in wanted:
                    recs.append((None, None))
                    continue
                try:
                    raw = reader.raw_at(p)
                    rec = verify_frame(raw, reader.max_payload)
                    if shift is None:
                        shift = self._shift(now, rec.timestamp)
                    # (verify_frame checked the CRC)
                    data = retimestamp(raw, rec.timestamp + shift, verify=False)
                    recs.append((data, peek(data)))
                    for a in reader.audio_before(p):
                        try:
                            audio.append(shift_timestamp(a, shift))
                        except RecordError:  # a damaged packet: a 20 ms hole, not a stop
                            pass
                except (RecordError, OSError) as e:
                    recs.append((None, e))
            out.append((p, recs, audios))
        return out

    async def _read(self, positions):
        """:meth:`_load` in a worker thread: the default pool for a shared player, the
        cursors' own small pool for a per-viewer cursor, so that a burst of sessions (each
        reading its first frames at once) queues behind itself, never in front of the
        shared playback's reads, and keeps at most ``CURSOR_READ_THREADS`` threads busy
        (and contending for the GIL with the event loop)."""
        pool = cursor_reads() if self.stream.private else None
        return await asyncio.get_running_loop().run_in_executor(pool, self._load, positions, self._wanted())

    def _wanted(self) -> set[int] | None:
        """The outputs worth reading: all of a shared player's (its streams keep the GOP for
        late joiners of any rendition); a cursor's with viewers or a decoder listening."""
        if not self.stream.private:
            return None
        wanted = {i for i, (stream, _, _) in enumerate(self.outputs) if stream.viewers or stream.listeners}
        return wanted or None  # (none yet: a viewer still subscribing; read them all)

    def _restart(self) -> None:
        for stream, _, _ in self.outputs:
            stream.restart_sequence()

    def _publish(self, entry, audio: bool = True) -> Item | None:
        """Publish one loaded position in every rendition read, its audio first (``audio``);
        the first item published (None when every record read was damaged)."""
        position, recs, audios = entry
        first = None
        for (stream, reader, path), (data, meta), sound in zip(self.outputs, recs, audios):
            if data is None and meta is None:
                continue  # not read (no viewer of that rendition)
            if audio:
                for a in sound:
                    stream.publish_audio(a, peek(a))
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
                    if first is None:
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
        index = reader.index
        offset = int(index[position]["offset"]) if position < len(index) else -1  # (a rebuild may shorten it)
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
        (entry,) = await self._read((position,))
        self._index_changed()
        if position in self._after_gaps:
            self._restart()  # damaged bytes were skipped before it: viewers resume at a keyframe
        self._publish(entry)
        return True

    async def run(self) -> None:
        period = 1.0 / self.header.fps
        next_t = time.monotonic()
        while True:
            if not self.watched:  # a cursor without viewers: nothing to read
                self.parked = True
                try:
                    await self._sleep()
                finally:
                    self.parked = False
                next_t = time.monotonic()
                continue
            if self._stale:  # a viewer joined the cursor: show it the frame the cursor is at
                async with self._lock:
                    self._stale = False
                    if self.shown is not None:
                        await self._show(self.shown)
                next_t = time.monotonic() + period
                continue
            if not self.playing:
                await self._sleep()
                next_t = time.monotonic()
                continue
            delay = next_t - time.monotonic()
            if delay > 0:
                if await self._sleep(delay):
                    continue  # a control action (or a viewer change) came in: re-evaluate
            async with self._lock:
                advanced = await self._advance()
            if not advanced:
                continue
            next_t += period
            if time.monotonic() - next_t > CATCH_UP_S:
                next_t = time.monotonic()  # a long stall: start the schedule over instead of bursting

    async def _sleep(self, timeout: float | None = None) -> bool:
        """Wait for :attr:`_wake` (a control action, a viewer change) or ``timeout``; True
        when woken."""
        self._wake.clear()
        try:
            await asyncio.wait_for(self._wake.wait(), timeout)
            return True
        except asyncio.TimeoutError:
            return False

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
        if self.stream.private:
            # A cursor's streams and the player refer to each other: without this the pair
            # (and whatever records its viewers' queues still held) would wait for a full
            # garbage collection, which may not come for a long time (docs/SECURITY.md).
            for stream, _, _ in self.outputs:
                stream.controls = None

    @staticmethod
    def _close(readers: dict[str, RecordingReader]) -> None:
        for r in readers.values():
            r.close()
