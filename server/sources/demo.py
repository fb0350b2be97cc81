"""The built-in demo: the synthetic performer encoded ONCE into the data-dir cache
(``DATA/demo/*.t360``; the cache key is the profile, frame count, codecs, QP or ladder
rungs, GOP, format version and the performer's source), then played like a recording.

The demo is a bitrate ladder (``config.demo_ladder``, docs/FORMAT.md 5.3): every rendition
holds ladder records, the MSB once and one LSB per rung, all encoded in one pass (the rungs
share everything but their LSB encodes) and viewers get the rung their link carries."""
from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import json
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from viewer_py.format.recording import RecordingError, RecordingReader, RecordingWriter, index_path
from viewer_py.format.records import FORMAT_VERSION, StreamHeader, peek
from viewer_py.format.renditions import rendition_path

from ..config import ServerConfig
from ..hub import Hub
from .base import Source, session_limits
from .player import RecordingPlayer

log = logging.getLogger("tele360.server")


def demo_cache_key(config: ServerConfig) -> tuple[str, dict]:
    from viewer_py.codec import audio
    from viewer_py.synth import performer, soundtrack
    from viewer_py.synth.profiles import get_profile

    prof = get_profile(config.demo_profile)
    try:
        perf_src = hashlib.sha256(b"".join(Path(m.__file__).read_bytes()
                                           for m in (performer, soundtrack, audio))).hexdigest()[:16]
    except OSError:
        perf_src = "unknown"
    ladder = config.demo_ladder
    key = {
        "format_version": FORMAT_VERSION, "profile": config.demo_profile,
        "views": prof.views, "width": prof.width, "height": prof.height, "fps": prof.fps,
        "frames": config.demo_frames, "codec": "+".join(config.demo_codecs), "qp": ladder[0], "gop": config.demo_gop,
        "performer": perf_src,
    }
    if len(ladder) > 1:  # (one rung: the key of the demo before ladders, so its cache still hits)
        key["rungs"] = ladder
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    name = (f"demo-{config.demo_profile}-{config.demo_frames}f-{'+'.join(config.demo_codecs)}"
            f"-qp{'-'.join(map(str, ladder))}-v{FORMAT_VERSION}-{digest}")
    return name, key


class EncodeCancelled(Exception):
    """The server stopped while the demo was being encoded."""


def _cache_files(config: ServerConfig) -> list[Path]:
    """The cache entry's files: the primary recording, then the other renditions'."""
    final = config.cache_dir / f"{demo_cache_key(config)[0]}.t360"
    return [final] + [rendition_path(final, c) for c in config.demo_codecs[1:]]


def cached_demo_recording(config: ServerConfig) -> Path | None:
    """The demo's cached primary recording if every rendition of it is complete and clean."""
    finals = _cache_files(config)
    if not all(f.is_file() for f in finals):
        return None
    try:
        readers = [RecordingReader(f) for f in finals]
        try:
            ok = all(len(r) == config.demo_frames and r.report.clean for r in readers)
        finally:
            for r in readers:
                r.close()
    except RecordingError as e:
        log.warning("demo cache entry unreadable: re-encoding", extra={"kv": {"file": str(finals[0]), "error": str(e)}})
        return None
    if not ok:
        log.warning("demo cache entry incomplete: re-encoding", extra={"kv": {"file": str(finals[0])}})
        return None
    log.info("demo cache hit", extra={"kv": {"file": str(finals[0]), "frames": config.demo_frames,
                                             "renditions": ",".join(config.demo_codecs),
                                             "rungs": ",".join(map(str, config.demo_ladder))}})
    return finals[0]


def top_rung_config(config: ServerConfig) -> ServerConfig:
    """The demo with only its best rung (frame records): what the first start serves while
    the ladder is encoded behind it."""
    return dataclasses.replace(config, demo_rungs=[], demo_qp=config.demo_ladder[0])


def ensure_demo_recording(config: ServerConfig, on_progress=None, cancel: threading.Event | None = None,
                          on_headers=None) -> tuple[Path, dict]:
    """The cached demo recording (its primary file; the other renditions lie beside it),
    encoding it first if needed. Runs in a worker thread; setting ``cancel`` stops an
    encode between frames (raising EncodeCancelled).

    The encode goes to temporary names and is renamed into place only when complete
    (renditions and indexes first, the primary file last), so a killed encode never leaves
    a broken cache entry."""
    from viewer_py.codec.audio import AudioInterleaver, audio_header_extra, encode_pcm
    from viewer_py.codec.renditions import RenditionEncoder
    from viewer_py.synth.performer import SyntheticPerformer
    from viewer_py.synth.soundtrack import soundtrack

    if cancel is not None and cancel.is_set():  # the server stopped before the encode began
        raise EncodeCancelled("demo encode cancelled before it started")
    hit = cached_demo_recording(config)
    if hit is not None:
        return hit, {"cache": "hit", "file": hit.name, "renditions": config.demo_codecs, "rungs": config.demo_ladder}
    cache = config.cache_dir
    codecs = config.demo_codecs
    finals = _cache_files(config)
    final = finals[0]
    cache.mkdir(parents=True, exist_ok=True)
    tmps = [cache / f".{f.name[:-len('.t360')]}.{os.getpid()}.tmp.t360" for f in finals]
    for p in tmps + [index_path(t) for t in tmps]:
        p.unlink(missing_ok=True)
    performer = SyntheticPerformer(config.demo_profile)
    prof = performer.profile
    n = config.demo_frames
    ladder = config.demo_ladder
    log.info("demo encode start", extra={"kv": {
        "profile": config.demo_profile, "views": prof.views, "tile": f"{prof.width}x{prof.height}", "frames": n,
        "codec": ",".join(codecs), "rungs": ",".join(map(str, ladder)), "cache": str(final)}})
    bar = None
    if config.progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=n, unit="frame", desc="encoding demo", leave=False)
        except ImportError:
            bar = None
    t0 = time.perf_counter()
    rate = {"rungs": ladder} if len(ladder) > 1 else {"qp": ladder[0]}
    enc = RenditionEncoder(prof.views, prof.width, prof.height, prof.fps, codecs=codecs, gop=config.demo_gop,
                           profile=config.demo_profile, **rate)
    # the soundtrack (clicks at the footfalls, a tone after the arm; docs/AUDIO.md): encoded
    # once (~0.1 s for the 3 s loop), stored before the frames it goes with in every rendition
    sound = encode_pcm(soundtrack(n, prof.fps), start=0.0)  # (frame i is captured at i / fps)
    headers = {c: StreamHeader.from_json({**h.to_json(), "extra": {**h.extra, "audio": audio_header_extra()}})
               for c, h in enc.headers.items()}
    if on_headers:
        on_headers(list(headers.values()))  # viewers can pick a rendition while this runs
    writers = [RecordingWriter(t, headers[c], fsync_keyframes=False) for t, c in zip(tmps, codecs)]
    interleave = [AudioInterleaver(sound, prof.fps) for _ in writers]
    last_logged = -1
    try:
        for i in range(n):
            if cancel is not None and cancel.is_set():
                raise EncodeCancelled(f"demo encode cancelled after {i} of {n} frames")
            maps = performer.frame(i)
            for w, a, recs in zip(writers, interleave, enc.encode(maps).values()):
                for rec in recs:
                    for packet in a.before_frame(peek(rec).timestamp):
                        w.append(packet)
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
        for w, a, recs in zip(writers, interleave, enc.flush().values()):
            for rec in recs:
                for packet in a.before_frame(peek(rec).timestamp):
                    w.append(packet)
                w.append(rec)
            for packet in a.rest():
                w.append(packet)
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
                                               "rungs": ",".join(map(str, ladder)),
                                               "bytes": sum(f.stat().st_size for f in finals)}})
    return final, {"cache": "miss", "file": final.name, "encode_s": round(secs, 2), "renditions": codecs,
                   "rungs": ladder}


def _background_priority() -> None:
    """Lower this thread's CPU priority (Linux: nice is per thread, and the encoders' own
    threads started from it inherit it), so the ladder encoded behind a live demo leaves
    the CPU to serving first."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):  # not Linux, or not permitted: run at normal priority
        pass


class DemoSource(Source):
    """The demo stream. A ladder demo's first start must be as quick as a one-rung demo's:
    without the ladder in the cache, it encodes (or finds) the best rung alone, serves it at
    once, encodes the whole ladder behind it at a lower priority (the LSB encodes of the
    lower rungs are the extra cost; rung 0 comes out byte for byte the same), then serves
    the ladder instead: its viewers are disconnected once (1001) and reconnect to it. Later
    starts find the ladder in the cache."""

    kind = "demo"

    def __init__(self, config: ServerConfig, stream_id: str = "demo"):
        super().__init__(stream_id)
        self.config = config
        self._cancel = threading.Event()
        self.planned_headers: list[StreamHeader] = []  # the renditions' headers, once the encode starts
        self._ladder_task: asyncio.Task | None = None

    async def stop(self) -> None:
        self._cancel.set()  # an encode still running stops at the next frame
        if self._ladder_task is not None:
            await asyncio.gather(self._ladder_task, return_exceptions=True)
        await super().stop()

    def _progress(self, frac: float) -> None:
        self.progress = frac

    def _planned(self, headers: list[StreamHeader]) -> None:
        self.planned_headers = headers

    def _player(self, path: Path) -> RecordingPlayer:
        return RecordingPlayer(self.id, path, source="demo", loop=True, queue_frames=self.config.queue_frames,
                               **session_limits(self.config))

    async def start(self, hub: Hub) -> None:
        self.state = "preparing"
        config = self.config
        try:
            # a ladder not yet in the cache: its best rung first (as quick as a one-rung demo)
            ladder_later = len(config.demo_ladder) > 1 and await asyncio.to_thread(cached_demo_recording, config) is None
            first = top_rung_config(config) if ladder_later else config
            path, info = await asyncio.to_thread(ensure_demo_recording, first, self._progress, self._cancel,
                                                 self._planned)
            self.progress = 1.0
            self.info.update(info)
            player = await asyncio.to_thread(self._player, path)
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
                                                    "codec": player.header.codec, "frames": len(player.reader),
                                                    "rungs": ",".join(map(str, info["rungs"]))}})
        if ladder_later:
            self.info["ladder"] = "encoding"
            self._ladder_task = asyncio.get_running_loop().create_task(self._serve_ladder(hub))

    def _encode_ladder(self) -> tuple[Path, dict]:
        _background_priority()
        return ensure_demo_recording(self.config, cancel=self._cancel)

    async def _serve_ladder(self, hub: Hub) -> None:
        """Encode the ladder behind the live best rung, then play it in its place."""
        # a thread of its own: its lowered priority must not stay with a shared worker thread
        pool = ThreadPoolExecutor(1, thread_name_prefix="demo-ladder")
        try:
            path, info = await asyncio.get_running_loop().run_in_executor(pool, self._encode_ladder)
            player = await asyncio.to_thread(self._player, path)
        except EncodeCancelled:
            return
        except Exception as e:  # the one-rung demo plays on
            self.info["ladder"] = f"failed: {type(e).__name__}: {e}"
            log.exception("demo ladder encode failed; the best rung alone plays on", extra={"kv": {"stream": self.id}})
            return
        finally:
            pool.shutdown(wait=False)
        if self._cancel.is_set():
            await player.stop()
            return
        old, self.player = self.player, player
        hub.add(player.stream)  # new viewers get the ladder from here
        player.start()
        await old.stop()
        old.stream.close()  # its viewers are told 1001 (going away) and reconnect to the ladder
        self.info.update(ladder="ready", ladder_s=round(time.monotonic() - self.t0, 3), rungs=info["rungs"],
                         file=path.name, ladder_encode_s=info.get("encode_s"))
        log.info("demo ladder ready", extra={"kv": {"stream": self.id, "rungs": ",".join(map(str, info["rungs"])),
                                                    "ladder_s": self.info["ladder_s"]}})
        for f in _cache_files(top_rung_config(self.config)):  # (rung 0 of the ladder: the same frames)
            for q in (f, index_path(f)):
                q.unlink(missing_ok=True)
