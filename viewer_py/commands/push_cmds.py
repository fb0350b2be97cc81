"""``tele360 push``: replay a recording to a server as a live producer (the SDK's producer,
viewer_py/transport/producer.py; no server code)."""
from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from pathlib import Path

from ..cli import input_file
from .audio_opts import add_audio_arguments, load_audio_option


def register(sub) -> None:
    q = sub.add_parser(
        "push", help="replay a recording to a server as a live producer",
        description="Send a .t360 recording to a server's ingest endpoint at the recording's frame rate, as a "
                    "live producer would. The server's refusals (bad records) are printed; the push goes on. "
                    "A recording with renditions (encode --codec hevc,vp9) is sent whole: every rendition over "
                    "its own connection (URL?codec=CODEC); a URL that names ?codec= sends only that file.")
    q.add_argument("recording", type=Path, help=".t360 recording to send")
    q.add_argument("url", help="ingest URL, e.g. ws://127.0.0.1:8360/ingest/alice")
    q.add_argument("--token", default=None, help="ingest token (default $TELE360_INGEST_TOKEN)")
    q.add_argument("--loop", action="store_true",
                   help="repeat forever (the header is re-sent at each loop: frame numbers start over)")
    q.add_argument("--fps", type=float, default=None, help="send rate (default: the recording's fps)")
    q.add_argument("--fast", action="store_true", help="send as fast as the connection allows (no pacing)")
    q.add_argument("--keep-timestamps", action="store_true",
                   help="keep the recorded capture timestamps (default: rewrite them to the send time)")
    q.add_argument("--record", action="store_true", help="ask the server to record this stream (?record=1)")
    q.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    add_audio_arguments(q, "the stream (instead of the recording's own)")
    q.set_defaults(handler=cmd_push)


def cmd_push(args) -> int:
    return asyncio.run(push_renditions(args))


async def push_renditions(args) -> int:
    """Every rendition of the recording at once, one producer connection each (docs/SERVER.md
    "Renditions"); a plain recording, or a URL naming ?codec=, is one push."""
    from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

    from ..format.renditions import rendition_files

    u = urlsplit(args.url)
    query = parse_qsl(u.query)
    if any(k == "codec" for k, _ in query):
        return await push(args)
    files = rendition_files(input_file(args.recording))
    if len(files) == 1:
        return await push(args)
    runs = []
    for codec, path in files.items():
        url = urlunsplit((u.scheme, u.netloc, u.path, urlencode(query + [("codec", codec)]), ""))
        runs.append(push(argparse.Namespace(**{**vars(args), "recording": path, "url": url})))
    return max(await asyncio.gather(*runs))


async def push(args) -> int:
    from ..codec.audio import (DEFAULT_AUDIO_BITRATE, AudioInterleaver, SteadyShift, audio_header_extra, encode_pcm,
                               fit_audio)
    from ..format.recording import RecordingReader
    from ..format.records import StreamHeader, peek, shift_timestamp
    from ..transport.producer import Producer, retimestamp

    token = args.token or os.environ.get("TELE360_INGEST_TOKEN")

    def show(err: dict) -> None:
        frame = err.get("frame")
        where = f"frame {frame}" if frame is not None else "record"
        print(f"tele360 push: server refused {where}: {err.get('error')}", file=sys.stderr, flush=True)


    pcm = load_audio_option(args)
    with RecordingReader(input_file(args.recording)) as reader:
        if len(reader) == 0:
            raise ValueError(f"{args.recording}: no frame records to send")
        fps = args.fps or reader.header.fps
        header = reader.header
        sound = None  # --audio: the packets of one pass over the frames, timestamps from 0
        muted = args.fast or abs(fps - reader.header.fps) > 1e-6
        if muted and (pcm is not None or "audio" in (header.extra or {})):
            print(f"tele360 push: sending at {'max' if args.fast else f'{fps:g}'} fps, not the recording's "
                  f"{reader.header.fps:g}: the sound is left out (it plays only at the recording's rate)",
                  file=sys.stderr, flush=True)
            pcm = None
        if pcm is not None:
            pcm, note = fit_audio(pcm, len(reader) / reader.header.fps, f"the audio ({args.audio.name})")
            if note:
                print(f"tele360 push: {note}", file=sys.stderr, flush=True)
            bitrate = args.audio_bitrate or DEFAULT_AUDIO_BITRATE
            sound = encode_pcm(pcm, 0.0, bitrate)
            header = StreamHeader.from_json({**header.to_json(), "extra": {
                **(header.extra or {}), "audio": audio_header_extra(1, bitrate)}})
        period = 0.0 if args.fast else 1.0 / fps
        producer = Producer(args.url, token, on_error=show, record=args.record)
        await producer.connect()  # a ProducerError is reported by viewer_py/cli.py (exit code 4)
        print(f"tele360 push: sending {args.recording} ({len(reader)} frames, {reader.header.codec}, "
              f"{reader.header.views} views {reader.header.tile_width}x{reader.header.tile_height}) "
              f"to {producer.url} at {'max' if args.fast else f'{fps:g}'} fps{' looping' if args.loop else ''}",
              flush=True)
        sent = 0
        t0 = time.monotonic()
        next_t = t0
        try:
            while True:
                await producer.send_header(header)
                interleave = AudioInterleaver(sound, reader.header.fps) if sound is not None else None
                shift = SteadyShift()  # send time - stored time, for the frames and their sound
                sound_shift = SteadyShift()  # --audio: send time - the sound's own timeline
                for i in range(len(reader)):
                    if args.frames is not None and sent >= args.frames:
                        break
                    raw = reader.raw_at(i)
                    stored_ts = peek(raw).timestamp
                    # the send time, as one steady offset for a frame and its sound (SteadyShift)
                    now = stored_ts if args.keep_timestamps else stored_ts + shift(time.time(), stored_ts)
                    data = raw if args.keep_timestamps else retimestamp(raw, now)
                    # its sound first, moved to the frame's (new) time: one clock for both
                    if interleave is not None:
                        rel = i / reader.header.fps
                        for a in interleave.before_frame(rel):
                            await producer.send_audio(shift_timestamp(a.to_bytes(), sound_shift(now, rel)))
                    elif not muted:
                        for a in reader.audio_before(i):
                            await producer.send_audio(a if args.keep_timestamps else shift_timestamp(a, now - stored_ts))
                    await producer.send_record(data)
                    sent += 1
                    if period:
                        next_t += period
                        delay = next_t - time.monotonic()
                        if delay > 0:
                            await asyncio.sleep(delay)
                        elif delay < -period:
                            next_t = time.monotonic()
                if not args.loop or (args.frames is not None and sent >= args.frames):
                    break
            await asyncio.sleep(0.2)  # let refusals of the last records arrive
        finally:
            await producer.close()
        secs = time.monotonic() - t0
        print(f"tele360 push: sent {sent} frames in {secs:.1f} s ({sent / max(secs, 1e-9):.1f} fps, "
              f"{producer.bytes_sent / max(secs, 1e-9) * 8 / 1e6:.1f} Mbit/s), {len(producer.errors)} refused", flush=True)
        return 1 if producer.errors else 0
