"""Recording a live stream: :class:`StreamRecorder` appends it to ``DATA/recordings/``
through ``RecordingWriter`` (one write + flush per record, fsync at keyframes in a
:class:`Syncer` thread, index on close); the recordings folder's listing and safe paths."""
from __future__ import annotations

import logging
import collections
import os
import queue
import threading
import time
from pathlib import Path

from viewer_py.format.recording import RecordingWriter

from ..config import valid_name
from ..hub import Item, Stream

log = logging.getLogger("tele360.server")


def recording_name(stream_id: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{stream_id[:40]}-{stamp}"


AUDIO_BEFORE_KEY = 50  # audio packets kept while waiting for a file's first keyframe (1 s)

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
        # audio that came before the first keyframe of a file: the sound of that keyframe
        # arrives just before it (docs/FORMAT.md 6), so it is written when the file opens
        self._early_audio: collections.deque = collections.deque(maxlen=AUDIO_BEFORE_KEY)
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
            if item.kind == "audio":  # between the frames, where it came (docs/FORMAT.md 6)
                if self.writer is not None:
                    self.writer.append(item.data)
                else:
                    self._early_audio.append(item)
                return
            if self.last_index is not None and item.frame_index <= self.last_index:
                self._close_writer()  # frame numbers started over: a new sequence, a new file
            if self.writer is None:
                if not item.keyframe:
                    return
                self._open()
                for a in self._early_audio:  # (the sound from one frame period before the keyframe on)
                    if a.capture_ts >= item.capture_ts - 1.0 / self.stream.header.fps:
                        self.writer.append(a.data)
                self._early_audio.clear()
            self.writer.append(item.record_bytes)  # a ladder record keeps the MSB once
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
