"""``tele360 snapshot | render`` (docs/VIEWER.md; import-ply / export-ply: interop_cmds.py)."""
from __future__ import annotations

import argparse
import logging
import math
import time
from fractions import Fraction

import numpy as np

from ..cli import UsageError, input_file, output_path
from .format_cmds import add_rung_argument, rung_option
from ..render.cameras_spec import (
    ACCEPTED_FORMS, CameraSpecError, load_camera_path, parse_background, parse_camera_spec, parse_size,
)

log = logging.getLogger(__name__)

CAMERA_HELP = f"camera: {ACCEPTED_FORMS}"
# Default picture size for view:/orbit: cameras: the stream's tile size, scaled up (same
# aspect) so its longer side is at least this; an imported PLY's tiles can be 108x108.
MIN_DEFAULT_SIDE = 512
SIZE_HELP = (f"WxH or S (default: the camera file's size, else the stream's tile size scaled up so its "
             f"longer side is at least {MIN_DEFAULT_SIDE})")


def register(sub) -> None:
    p = sub.add_parser(
        "snapshot", help="render one frame of a recording or live stream to a PNG",
        description="Render one frame of a recording (.t360) or a live stream (ws://...) from a camera "
                    "into a PNG. The same input always gives the same bytes.")
    p.add_argument("source", help="recording file, or live stream URL (ws://HOST:PORT/ws/STREAM)")
    p.add_argument("--frame", type=int, default=None,
                   help="frame index (default: the first frame; live: the first to arrive, or wait for this index)")
    p.add_argument("--camera", default="view:0", help=f"{CAMERA_HELP} (default view:0)")
    p.add_argument("--size", default=None, help=SIZE_HELP)
    p.add_argument("--background", default="0,0,0", help="R,G,B in 0..1 (or 0..255), or black/white/gray (default black)")
    p.add_argument("--timeout", type=float, default=30.0, help="live streams: seconds to wait for the frame (default 30)")
    p.add_argument("-o", "--output", required=True, help="PNG file to write")
    add_rung_argument(p)
    _quilt_args(p)
    p.set_defaults(handler=cmd_snapshot)

    p = sub.add_parser(
        "render", help="render a recording (or live stream) to an H.264 MP4 while the camera moves",
        description="Play a recording while the camera orbits (--orbit-speed) or follows a camera path "
                    "(--camera-path); write H.264 (libx264, yuv420p, CRF 18) MP4.")
    p.add_argument("source", help="recording file, or live stream URL (ws://...)")
    p.add_argument("-o", "--output", required=True, help="MP4 file to write")
    motion = p.add_mutually_exclusive_group()
    motion.add_argument("--orbit-speed", type=float, default=None,
                        help="degrees per second the camera turns about the vertical axis through the orbit "
                             "target (default 30; 0: still)")
    motion.add_argument("--camera-path", default=None, help="camera path JSON (keyframes or one camera per frame)")
    p.add_argument("--camera", default="orbit:0,10",
                   help=f"start camera for --orbit-speed: {ACCEPTED_FORMS} (default orbit:0,10)")
    p.add_argument("--size", default=None, help=SIZE_HELP + "; even")
    p.add_argument("--fps", type=float, default=None, help="output frame rate (default: the path's, else the stream's)")
    p.add_argument("--frames", default=None, help="frame indices A:B to play, B excluded (default all; '10:' or ':50')")
    p.add_argument("--loop-count", type=int, default=1, help="times to play the frames (default 1)")
    p.add_argument("--duration", type=float, default=None,
                   help="video length in seconds (default: loop-count x the played frames' duration; "
                        "live streams: 10); the sequence loops as needed")
    p.add_argument("--background", default="0,0,0", help="R,G,B in 0..1 (or 0..255), or black/white/gray (default black)")
    p.add_argument("--crf", type=int, default=18, help="x264 constant rate factor (default 18)")
    p.add_argument("--no-audio", action="store_true",
                   help="leave the stream's sound out (by default the MP4 carries it as an Opus track)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_rung_argument(p)
    _quilt_args(p)
    p.set_defaults(handler=cmd_render)


def _quilt_args(p) -> None:
    """--quilt CxR / --cone DEG (viewer_py/render/quilt.py, docs/VIEWER.md "Light-field quilts")."""
    from ..render.quilt import DEFAULT_CONE_DEG, QuiltError, check_cone, parse_quilt

    def typed(parse):
        def f(text):
            try:
                return parse(text)
            except QuiltError as e:
                raise argparse.ArgumentTypeError(str(e)) from None
        return f

    p.add_argument("--quilt", type=typed(parse_quilt), default=None, metavar="CxR",
                   help="write a light-field quilt of C x R views instead of one view (Looking Glass order: "
                        "view 0 = leftmost, bottom-left tile); --size is then the whole quilt's size "
                        "(default: tiles of the camera's size)")
    p.add_argument("--cone", type=typed(check_cone), default=DEFAULT_CONE_DEG, metavar="DEG",
                   help=f"quilt view cone in degrees (default {DEFAULT_CONE_DEG:g})")


def _fail(cmd: str, msg: str) -> int:
    """Bad arguments: one line and exit code 2 (viewer_py/cli.py reports it)."""
    raise UsageError(msg)


def _size_and_background(args):
    """--size and --background, checked (exit code 2 when bad); the source checked too."""
    if "://" not in str(args.source):  # URLs: open_source names a bad scheme
        input_file(args.source)
    try:
        return (parse_size(args.size) if args.size else None), parse_background(args.background)
    except ValueError as e:
        raise UsageError(str(e)) from None


def default_size(spec, header, size):
    """``size`` if given; None for a camera file (its own size); else the tile size scaled
    up to MIN_DEFAULT_SIDE on its longer side."""
    if size is not None or spec.kind == "json" or header is None:
        return size
    w, h = header.tile_width, header.tile_height
    k = max(1.0, MIN_DEFAULT_SIDE / max(w, h))
    return round(w * k), round(h * k)


def _camera_spec(cmd: str, text: str):
    try:
        return parse_camera_spec(text), None
    except CameraSpecError as e:
        return None, _fail(cmd, str(e))


# ---- snapshot -------------------------------------------------------------------------------
def cmd_snapshot(args) -> int:
    from ..viewer import open_source, render, render_frame_quilt, save_png

    spec, err = _camera_spec("snapshot", args.camera)
    if err is not None:
        return err
    size, bg = _size_and_background(args)
    output_path(args.output, force=True)
    with open_source(args.source, **rung_option(args)) as src:
        frame = src.frame(args.frame, timeout=args.timeout)
        try:
            if args.quilt:
                img, _ = render_frame_quilt(frame, spec, *args.quilt, args.cone, size, bg, header=src.header)
            else:
                img = render(frame, spec, default_size(spec, src.header, size), bg, header=src.header)
        except CameraSpecError as e:  # QuiltError is a CameraSpecError
            return _fail("snapshot", str(e))
    save_png(img, args.output)
    print(f"{args.output}: frame {frame.frame_index}, {len(frame)} Gaussians, {img.shape[1]}x{img.shape[0]}, "
          f"camera {args.camera}")
    if frame.live is not None:  # a live stream's frame: its glass-to-glass latency and rung
        from .live_cmds import timing_line

        print(f"{args.output}: {timing_line(frame.live)}")
    return 0


# ---- render ---------------------------------------------------------------------------------
def _parse_frames(text: str | None) -> tuple[int | None, int | None]:
    if text is None:
        return None, None
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a = int(parts[0]) if parts[0].strip() else None
        b = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise ValueError(f"bad --frames {text!r}: expected A:B (frame indices, B excluded; either may be omitted)") from None
    if a is not None and b is not None and b <= a:
        raise ValueError(f"bad --frames {text!r}: B must be greater than A")
    return a, b


def _even(size, explicit: bool, what: str):
    w, h = size
    if w % 2 == 0 and h % 2 == 0:
        return size
    if explicit:
        raise ValueError(f"--size {w}x{h}: H.264 in yuv420p needs even width and height "
                         f"(try {w - w % 2 or 2}x{h - h % 2 or 2})")
    ew, eh = max(2, w - w % 2), max(2, h - h % 2)
    log.info("%s size %dx%d is odd: rendering %dx%d (yuv420p needs even sizes)", what, w, h, ew, eh)
    return ew, eh


def cmd_render(args) -> int:
    import av
    from tqdm import tqdm

    from ..render.cameras_spec import orbit_target
    from ..viewer import (
        SequencePlayer, frame_gaussians, get_renderer, open_source, render_gaussians, resolve_camera,
        rotate_about_vertical,
    )

    spec, err = _camera_spec("render", args.camera)
    if err is not None:
        return err
    try:
        path = load_camera_path(args.camera_path) if args.camera_path else None
    except CameraSpecError as e:
        return _fail("render", str(e))
    if args.loop_count < 1:
        return _fail("render", f"--loop-count must be >= 1, got {args.loop_count}")
    if args.duration is not None and not args.duration > 0:
        return _fail("render", f"--duration must be > 0, got {args.duration}")
    if not 0 <= args.crf <= 51:
        return _fail("render", f"--crf must be in 0..51, got {args.crf}")
    size, bg = _size_and_background(args)
    try:
        if size is not None:
            _even(size, True, "--size")
        a, b = _parse_frames(args.frames)
    except ValueError as e:
        raise UsageError(str(e)) from None
    speed = 30.0 if args.orbit_speed is None else float(args.orbit_speed)
    if not math.isfinite(speed):
        return _fail("render", "--orbit-speed must be finite")

    out = output_path(args.output, force=True)
    src = open_source(args.source, **rung_option(args))
    try:
        header = src.header
        stream_fps = float(header.fps)
        fps = args.fps or (path.fps if path is not None and path.fps else None) or stream_fps
        if not 0 < fps <= 240:
            return _fail("render", f"--fps must be in (0, 240], got {fps}")
        if src.is_live:
            player = None
            first = src.frame(None)
            if a is not None:
                first = next(iter(src.frames(a, b)))
            live_frames = src.frames(a, b)
            duration = args.duration or 10.0
        else:
            seq = [i for i in src.frame_indices if (a is None or i >= a) and (b is None or i < b)]
            if not seq:
                return _fail("render", f"--frames {args.frames}: no frames there (the recording holds "
                                       f"{src.frame_indices[0]} .. {src.frame_indices[-1]})")
            player = SequencePlayer(src, seq)
            first = player.get(0)
            duration = args.duration or args.loop_count * len(seq) / stream_fps
        n_out = max(1, int(round(duration * fps)))
        g0 = frame_gaussians(first)
        cams = np.asarray(first.cameras)
        target = orbit_target(dict(header.extra or {}), cams, g0.positions)

        def resolve(s):
            return resolve_camera(s, first, size, header, g0)

        try:
            if path is not None:
                bound = path.bind(resolve)
                c0 = bound.first()
                w, h = _even(size or (c0.width, c0.height), size is not None, "camera path")
            else:
                start = resolve_camera(spec, first, default_size(spec, header, size), header, g0)
                w, h = _even(size or (start.width, start.height), size is not None, "camera")
                start = start if (start.width, start.height) == (w, h) else start.resized(w, h)
        except CameraSpecError as e:
            return _fail("render", str(e))

        quilt = None
        if args.quilt:  # w x h is the whole quilt (default: tiles of the camera's size)
            from ..render.quilt import focal_distance, quilt_frame, quilt_layout

            c0 = bound.first() if path is not None else start
            focal_distance(c0, target)  # a focus behind the camera fails here, before the video
            q0 = quilt_layout(*args.quilt, size and (w, h), (c0.width, c0.height))
            w, h = _even((q0.width, q0.height), size is not None, "quilt")
            quilt = quilt_layout(*args.quilt, (w, h))
        renderer = get_renderer(quilt.tile_width, quilt.tile_height, bg) if quilt else get_renderer(w, h, bg)
        tmp = out.with_name(out.name + ".tmp.mp4")
        audio_note = ""
        container = av.open(str(tmp), mode="w", format="mp4")
        try:
            stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            stream.options = {"crf": str(args.crf), "preset": "medium"}
            if player is not None and not args.no_audio:  # a recording's sound, under the same clock
                sound = _recording_sound(src, seq, n_out / fps)
                if sound is not None:
                    audio_note = _mux_sound(container, sound)
            t0 = time.perf_counter()
            first_ts: float | None = None  # a live stream's first rendered frame: where its sound starts
            for k in tqdm(range(n_out), desc="rendering", unit="frame", disable=args.no_progress):
                t = k / fps
                if player is not None:
                    frame = player.get(int(math.floor(t * stream_fps + 1e-9)))
                elif k == 0:
                    frame = first
                else:
                    try:
                        frame = next(live_frames)
                    except StopIteration:
                        break
                if player is None and first_ts is None:
                    first_ts = frame.record.timestamp
                cam = bound.camera_at(t, k, w, h) if path is not None else (
                    rotate_about_vertical(start, target, speed * t) if speed else start)
                if quilt:
                    img = quilt_frame(renderer, frame_gaussians(frame), cam, target, quilt, args.cone)
                else:
                    img = render_gaussians(renderer, frame_gaussians(frame), cam)
                vf = av.VideoFrame.from_ndarray(img, format="rgb24")
                for pkt in stream.encode(vf):
                    container.mux(pkt)
            for pkt in stream.encode(None):
                container.mux(pkt)
            if player is None and not args.no_audio and first_ts is not None:  # a live stream's sound, as it came
                sound = src.audio(first_ts, n_out / fps)
                if sound is not None:
                    audio_note = _mux_sound(container, sound.pcm)
        finally:
            container.close()
        tmp.replace(out)
    finally:
        src.close()
    secs = time.perf_counter() - t0
    print(f"{out}: {n_out} frames, {w}x{h} at {fps:g} fps ({n_out / fps:.2f} s), rendered in {secs:.1f} s"
          + audio_note)
    return 0


def _recording_sound(src, seq: list[int], seconds: float):
    """The PCM under a render of the recording frames ``seq`` for ``seconds`` (looped as the
    picture loops: output time t shows frame seq[floor(t * fps) mod len]), or None."""
    tl = src.audio(seq[0], seq[-1])
    if tl is None or len(tl.pcm) == 0:
        return None
    n = int(round(seconds * 48000))
    reps = -(-n // len(tl.pcm))
    return np.tile(tl.pcm, (reps, 1))[:n]


def _mux_sound(container, pcm) -> str:
    """``pcm`` (48 kHz) as the MP4's Opus track from video time 0; the note for the summary."""
    from ..codec.audio import MAX_AUDIO_BITRATE, encode_pcm
    from ..codec.mp4 import add_opus_track, mux_audio
    from ..format.records import AUDIO_SAMPLE_RATE

    records = encode_pcm(pcm, 0.0, MAX_AUDIO_BITRATE)
    mux_audio(container, add_opus_track(container, pcm.shape[1]), records, 0.0)
    return f", with its sound ({len(pcm) / AUDIO_SAMPLE_RATE:.2f} s of Opus)"
