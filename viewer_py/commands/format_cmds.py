"""``tele360 synth | encode | decode | inspect | export-mp4 | import-mp4``."""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from ..cli import EXIT_FILE, CLIError, UsageError, input_file, output_path
from .audio_opts import add_audio_arguments, apply_audio, load_audio_option
from ..codec.defaults import DEFAULT_QP


def register(sub) -> None:
    p = sub.add_parser("synth", help="write Gaussian maps of the built-in synthetic performer",
                       description="Write frame_NNNNNN.npz Gaussian maps of the animated synthetic performer.")
    p.add_argument("-o", "--output", required=True, help="output folder (created; must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty folder, replacing its frames")
    p.add_argument("--profile", default="tiny", help="tiny (2x64^2), default (4x512^2) or paper (6x1024^2); default: tiny")
    p.add_argument("--frames", type=int, default=30, help="number of frames (default 30)")
    p.add_argument("--start", type=int, default=0, help="first frame index (default 0)")
    p.set_defaults(handler=cmd_synth)

    p = sub.add_parser("encode", help="encode Gaussian maps (or the synthetic performer) into a recording",
                       description="Encode a folder of Gaussian maps into a .t360 recording (two video streams).")
    p.add_argument("maps", help="folder of frame_NNNNNN.npz files, or synth:PROFILE[:FRAMES] for the built-in performer")
    p.add_argument("-o", "--output", required=True, help="recording file to write (.t360); must not exist unless --force")
    p.add_argument("--force", action="store_true", help="overwrite an existing recording")
    p.add_argument("--codec", default="hevc", type=_codecs, metavar="CODEC[,CODEC...]",
                   help="video codec: hevc, vp9 or av1 (default hevc); several, comma-separated, write renditions "
                        "(the same frames in each codec: OUTPUT for the first, OUTPUT-stem.CODEC.t360 beside it "
                        "for the others, docs/FORMAT.md 6.1)")
    p.add_argument("--qp", type=int, default=None,
                   help=f"LSB quantizer 0..51, 0 = lossless (default {DEFAULT_QP}, docs/RATE_DISTORTION.md); VP9 uses its 0..63 scale")
    p.add_argument("--rungs", type=rungs_type, default=None, metavar="QP,QP,...",
                   help="write a bitrate ladder instead: one LSB stream per rung at these QPs, best first "
                        "(e.g. 24,32,44), the lossless MSB stream once; hQP (last): a half-resolution rung, "
                        "a quarter of the Gaussians with their own MSB (e.g. 24,32,44,h38); viewers get the "
                        "rung their link carries (docs/FORMAT.md 5.3)")
    p.add_argument("--gop", type=int, default=30, help="frames per GOP; keyframes at the same frames in both streams (default 30)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the profile's, or 30; synth: the performer's capture timestamps follow it)")
    fold = p.add_mutually_exclusive_group()
    fold.add_argument("--fold", dest="fold", action="store_true", default=True, help="fold position low bytes (default)")
    fold.add_argument("--no-fold", dest="fold", action="store_false", help="plain split of position bytes")
    p.add_argument("--range-mode", default="keyframe", choices=["keyframe", "frame"],
                   help="quantization ranges change only at keyframes (default) or every frame")
    p.add_argument("--hardware", default="auto", choices=["auto", "never", "require"],
                   help="use hevc_nvenc when usable (auto), never, or fail without it")
    p.add_argument("--preset", default="live", choices=["live", "offline"],
                   help="encoder speed: live (fastest, default) or offline (slower, fewer bits; docs/RATE_DISTORTION.md)")
    p.add_argument("--bitrate", type=_bitrate, default=0,
                   help="target bitrate of both streams together, e.g. 80M or 20000k (LSB rate control with a "
                        "one-frame VBV buffer instead of the constant --qp; hevc and vp9)")
    p.add_argument("--no-padding", dest="padding", action="store_false",
                   help="leave empty LSB pixels 0 instead of filling them smoothly (to measure padding)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_audio_arguments(p)
    p.set_defaults(handler=cmd_encode)

    p = sub.add_parser("decode", help="decode a recording back into Gaussian maps",
                       description="Decode a recording into frame_NNNNNN.npz Gaussian maps (same format as the input).")
    p.add_argument("recording")
    p.add_argument("-o", "--output", required=True, help="output folder (created; must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty folder, replacing its frames")
    p.add_argument("--start", type=int, default=None, help="first frame index to write")
    p.add_argument("--stop", type=int, default=None, help="last frame index to write (inclusive)")
    add_rung_argument(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=cmd_decode)

    p = sub.add_parser("inspect", help="print a recording's header, frames, keyframes and bitrates",
                       description="Print a recording's stream header, frame count, keyframes, bytes per stream and bitrate.")
    p.add_argument("recording")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--frames", action="store_true", help="also list every frame")
    p.set_defaults(handler=cmd_inspect)

    p = sub.add_parser("export-mp4", help="export a recording to msb.mp4, lsb.mp4 and frames.jsonl",
                       description="Remux a recording (no re-encoding) into two MP4 files and a JSON-lines metadata file.")
    p.add_argument("recording")
    p.add_argument("-o", "--output", required=True, help="output folder (created)")
    add_rung_argument(p)
    p.set_defaults(handler=cmd_export_mp4)

    p = sub.add_parser("import-mp4", help="import an export-mp4 folder back into a recording",
                       description="Read msb.mp4, lsb.mp4 and frames.jsonl back into a .t360 recording.")
    p.add_argument("folder")
    p.add_argument("-o", "--output", required=True, help="recording file to write (.t360); must not exist")
    p.set_defaults(handler=cmd_import_mp4)


def _bitrate(text: str) -> int:
    """'80M', '2500k', '1.5G' or plain bit/s -> bit/s."""
    t = text.strip()
    scale = {"k": 1e3, "m": 1e6, "g": 1e9}.get(t[-1:].lower(), 1)
    try:
        value = float(t[:-1] if scale != 1 else t) * scale
    except ValueError:
        raise argparse.ArgumentTypeError(f"bitrate {text!r}: expected a number with an optional k/M/G suffix, e.g. 80M") from None
    if not value > 0 or value != value:
        raise argparse.ArgumentTypeError(f"bitrate {text!r} must be positive")
    return int(value)


def rungs_type(text: str) -> list[tuple[int, int]]:
    from ..format.ladder import parse_rungs

    try:
        return parse_rungs(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _rung_number(text: str) -> int:
    try:
        r = int(text)
    except ValueError:
        r = -1
    if r < 0:
        raise argparse.ArgumentTypeError(f"rung {text!r}: expected 0 (the best) or a higher rung number")
    return r


def add_rung_argument(p) -> None:
    """``--rung N``: which rung of a ladder recording to play (docs/FORMAT.md 5.3)."""
    p.add_argument("--rung", type=_rung_number, default=None, metavar="N",
                   help="of a ladder recording, play rung N (default 0, the best; 'tele360 inspect' lists them); "
                        "of a live stream, ask the server for rung N (?rung=N; default: the server chooses)")


def rung_option(args) -> dict:
    """``{"rung": N}`` for open_source when --rung was given: a recording's rung (a
    UsageError when the recording has no rung N), or for a live stream the rung pinned with
    ``?rung=N`` (the server refuses one the stream lacks, naming its rungs)."""
    if args.rung is None:
        return {}
    if "://" in str(args.source):
        return {"rung": args.rung}
    return {"rung": check_rung(input_file(args.source), args.rung)}


def check_rung(path, rung: int | None) -> int:
    """``rung`` (default 0) if the recording at ``path`` has it, else a UsageError naming its rungs."""
    from ..decode.frames import recording_rung_header
    from ..format.recording import RecordingError, RecordingReader

    rung = rung or 0
    with RecordingReader(path) as r:
        try:
            recording_rung_header(r, rung)
        except RecordingError as e:
            raise UsageError(str(e)) from None
    return rung


def _codecs(text: str) -> list[str]:
    from ..format.renditions import parse_codecs

    try:
        return parse_codecs(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _frames_source(spec: str, fps: float | None = None):
    """(iterator of GaussianMaps, count or None, profile name, fps). ``fps``: the rate asked
    for (--fps): the synthetic performer's capture timestamps follow it (frame i at i / fps),
    so that picture and a sound track laid on the frames' clock agree with the header's rate."""
    if spec.startswith("synth:"):
        from ..synth.performer import SyntheticPerformer
        from ..synth.profiles import get_profile

        parts = spec.split(":")
        prof = get_profile(parts[1] if len(parts) > 1 and parts[1] else "tiny")
        try:
            n = int(parts[2]) if len(parts) > 2 else 30
        except ValueError:
            raise UsageError(f"bad maps {spec!r}: expected synth:PROFILE[:FRAMES] with FRAMES a number") from None
        perf = SyntheticPerformer(prof)
        name = parts[1] if len(parts) > 1 else "tiny"
        rate = float(fps or prof.fps)
        return (dataclasses.replace(perf.frame(i), timestamp=i / rate) for i in range(n)), n, name, float(prof.fps)
    from ..format.maps import iter_maps_folder, list_maps_folder

    if not Path(spec).is_dir():
        raise CLIError(f"{spec}: not a folder of frame_NNNNNN.npz files (or synth:PROFILE[:FRAMES])", EXIT_FILE)
    return iter_maps_folder(spec), len(list_maps_folder(spec)), "", 30.0


def cmd_synth(args) -> int:
    from ..synth.performer import write_sequence
    from ..synth.profiles import get_profile

    try:
        get_profile(args.profile)  # an unknown profile fails before the folder is created
    except ValueError as e:
        raise UsageError(str(e)) from None
    output_path(args.output, folder=True, force=args.force)
    out = write_sequence(args.profile, args.frames, args.output, progress=True, start=args.start)
    print(f"wrote {args.frames} frames of the {args.profile} performer to {out}")
    return 0


def cmd_encode(args) -> int:
    from ..codec.sequence import encode_sequence
    from ..codec.renditions import encode_renditions
    from ..format.renditions import rendition_path

    from ..format.recording import index_path

    codecs = args.codec if isinstance(args.codec, list) else [args.codec]
    if args.rungs is not None and args.qp is not None:
        raise UsageError("--rungs sets every rung's LSB QP; leave out --qp")
    if args.rungs is not None and args.bitrate:
        raise UsageError("--rungs encodes each rung at a constant LSB QP; leave out --bitrate")
    out = output_path(args.output, force=args.force)
    pcm = load_audio_option(args)  # (before the long encode: a file that is not audio fails now)
    files = [out] + [rendition_path(out, c) for c in codecs[1:]]
    for f in files[1:]:
        output_path(f, force=args.force, what="rendition")
    if args.force:  # a RecordingWriter would append to an existing file
        for f in files:
            f.unlink(missing_ok=True)
            index_path(f).unlink(missing_ok=True)
    frames, total, profile, fps = _frames_source(args.maps, args.fps)
    rate = dict(rungs=args.rungs) if args.rungs is not None else dict(
        qp=DEFAULT_QP if args.qp is None else args.qp, bitrate=args.bitrate)
    kw = dict(progress=not args.no_progress, total=total, gop=args.gop, fps=args.fps or fps,
              fold=args.fold, range_mode=args.range_mode, hardware=args.hardware, profile=profile,
              preset=args.preset, padding=args.padding, **rate)
    if len(codecs) == 1:
        header, stats = encode_sequence(frames, out, codec=codecs[0], **kw)
        headers = {header.codec: header}
    else:
        headers, stats = encode_renditions(frames, out, codecs=codecs, **kw)
    for f, header in zip(files, headers.values()):
        size = f.stat().st_size
        secs = stats["frames"] / header.fps
        ladder = (f", ladder of {len(args.rungs)} rungs at LSB QP "
                  f"{','.join(('h' if d != 1 else '') + str(q) for q, d in args.rungs)}"
                  if args.rungs is not None else "")
        print(f"{f}: {stats['frames']} frames, {header.codec} via {header.encoder}{ladder}, {size / 1e6:.2f} MB, "
              f"{8 * size / secs / 1e6:.2f} Mbit/s at {header.fps:g} fps, encoded at {stats['fps']:.1f} fps"
              + (f", {stats['forced_keyframes']} extra keyframes for range changes" if stats["forced_keyframes"] else ""))
    apply_audio(args, pcm, files, "encode")
    return 0


def cmd_decode(args) -> int:
    from tqdm import tqdm

    from ..decode.frames import iter_recording
    from ..format.maps import frame_path
    from ..format.recording import RecordingReader

    with RecordingReader(input_file(args.recording)) as r:
        total = len(r)
    rung = check_rung(args.recording, args.rung)
    out = output_path(args.output, folder=True, force=args.force)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for fr in tqdm(iter_recording(args.recording, args.start, args.stop, threads="frame", rung=rung), total=total,
                   desc="decoding", unit="frame", disable=args.no_progress):
        fr.to_maps().save(frame_path(out, fr.frame_index))
        n += 1
    print(f"wrote {n} decoded frames to {out}")
    return 0


def recording_summary(path) -> dict:
    from ..format.ladder import LadderError, rungs_of
    from ..format.recording import RecordingReader
    from ..format.records import LadderRecord, RecordError

    with RecordingReader(path) as r:
        h = r.header
        try:
            rungs = rungs_of(h)
        except LadderError as e:
            raise RecordError(f"{path}: {e}") from None
        sizes, frames = [], []  # sizes: (MSB, LSB of rung 0, LSB of rung 1, ...) per frame
        half_msb = []  # the half-resolution rungs' MSB per frame (docs/FORMAT.md 5.3, revision 1.3)
        # The scan (no index, or a stale one) reports damage it skipped; with a sound index
        # every record is read here, and one that does not verify is listed, not fatal.
        damaged = [{"offset": off, "error": err} for off, err in r.report.damaged]
        for i, row in enumerate(r.index):
            f = {"frame_index": int(row["frame_index"]), "keyframe": bool(row["flags"] & 1),
                 "offset": int(row["offset"]), "bytes": int(row["length"])}
            try:
                rec = r[i]
                lsbs = rec.lsbs if isinstance(rec, LadderRecord) else [rec.lsb]
                if len(lsbs) != len(rungs):
                    raise RecordError(f"frame {rec.frame_index} carries {len(lsbs)} rungs, the header {len(rungs)}")
            except RecordError as e:
                damaged.append({"offset": f["offset"], "position": i, "frame_index": f["frame_index"],
                                "error": f"{type(e).__name__}: {e}"})
                f["damaged"] = True
                frames.append(f)
                continue
            sizes.append((len(rec.msb), *map(len, lsbs)))
            half_msb.append(len(rec.half_msb) if isinstance(rec, LadderRecord) else 0)
            frames.append(f)
        lens = np.array(sizes, dtype=np.int64).reshape(-1, 1 + len(rungs))
        report = r.report
        audio = [(a.timestamp, a.duration, len(a.to_bytes())) for a in r.iter_audio()]
    n = len(frames)
    dur = n / h.fps if n else 0.0

    def rate(total: int) -> float:
        return 8 * total / dur / 1e6 if dur else 0

    def per_frame(col: np.ndarray) -> float:
        return float(8 * col.mean()) if len(col) else 0

    out = {
        "file": str(path), "header": h.to_json(), "frames": n, "duration_s": round(dur, 3),
        "keyframes": [f["frame_index"] for f in frames if f["keyframe"]],
        "bytes": {"msb": int(lens[:, 0].sum()), "lsb": int(lens[:, 1].sum())},
        "bits_per_frame": {"msb": per_frame(lens[:, 0]), "lsb": per_frame(lens[:, 1])},
        "mbit_per_s": {"msb": rate(lens[:, 0].sum()), "lsb": rate(lens[:, 1].sum())},
        "damaged_records": damaged, "torn_tail_bytes": report.torn_tail_bytes, "frame_list": frames,
    }
    if audio:  # (docs/FORMAT.md 5.4: the records' bytes, envelope included, over the frames' duration)
        out["audio"] = {"packets": len(audio), "seconds": round(sum(d for _, d, _ in audio), 3),
                        "first_timestamp": audio[0][0], "bytes": sum(b for _, _, b in audio),
                        "kbit_per_s": round(8 * sum(b for _, _, b in audio) / dur / 1000, 1) if dur else 0.0,
                        "extra": (h.extra or {}).get("audio")}
    if "ladder" in (h.extra or {}):
        # "bytes"/"mbit_per_s" above are rung 0's; a viewer of rung r gets the MSB and LSB r
        # (a half-resolution rung's viewer gets the half MSB instead)
        msb_of = lambda entry: sum(half_msb) if entry.get("downsample", 1) != 1 else int(lens[:, 0].sum())  # noqa: E731
        out["ladder"] = [{**entry, "rung": i, "lsb_bytes": int(lens[:, 1 + i].sum()),
                          "lsb_mbit_per_s": rate(lens[:, 1 + i].sum()),
                          "mbit_per_s": rate(msb_of(entry) + lens[:, 1 + i].sum())}
                         for i, entry in enumerate(rungs)]
    return out


def cmd_inspect(args) -> int:
    s = recording_summary(input_file(args.recording))
    if not args.frames:
        s.pop("frame_list")
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    h = s["header"]
    ladder = s.get("ladder")
    qp = f"LSB QP {h['lsb_qp']}" if not ladder else f"ladder of {len(ladder)} rungs"
    print(f"{s['file']}")
    print(f"  codec {h['codec']} ({h['encoder']}), {h['views']} views of {h['tile_width']}x{h['tile_height']}, "
          f"{h['fps']:g} fps, GOP {h['gop']}, {qp}, fold {'on' if h['fold'] else 'off'}, "
          f"ranges per {h['range_mode']}, profile {h['profile'] or '-'}")
    print(f"  {s['frames']} frames ({s['duration_s']} s), {len(s['keyframes'])} keyframes at {s['keyframes'][:12]}"
          + (" ..." if len(s["keyframes"]) > 12 else ""))
    b, bpf, mbps = s["bytes"], s["bits_per_frame"], s["mbit_per_s"]
    if "audio" in s:
        a = s["audio"]
        print(f"  audio: Opus, {a['packets']} packets, {a['seconds']} s, {a['kbit_per_s']} kbit/s with records")
    print(f"  MSB: {b['msb']} bytes, {bpf['msb']:.0f} bits/frame, {mbps['msb']:.3f} Mbit/s"
          + (" (once, shared by every rung)" if ladder else ""))
    if ladder:
        for g in ladder:
            what = f"LSB QP {g['lsb_qp']}" if "lsb_qp" in g else "LSB"
            print(f"  rung {g['rung']} ({what}{', target ' + format(g['bitrate'] / 1e6, '.3g') + ' Mbit/s' if g.get('bitrate') else ''}): "
                  f"LSB {g['lsb_bytes']} bytes, {g['lsb_mbit_per_s']:.3f} Mbit/s; "
                  f"a viewer of this rung gets {g['mbit_per_s']:.3f} Mbit/s")
        print(f"  total {mbps['msb'] + sum(g['lsb_mbit_per_s'] for g in ladder):.3f} Mbit/s (what the producer sends)")
    else:
        print(f"  LSB: {b['lsb']} bytes, {bpf['lsb']:.0f} bits/frame, {mbps['lsb']:.3f} Mbit/s")
        print(f"  total {mbps['msb'] + mbps['lsb']:.3f} Mbit/s")
    if s["damaged_records"] or s["torn_tail_bytes"]:
        print(f"  damage: {len(s['damaged_records'])} damaged records, torn tail of {s['torn_tail_bytes']} bytes")
        for d in s["damaged_records"]:
            where = f"frame {d['frame_index']} (position {d['position']}) " if "frame_index" in d else ""
            print(f"    damaged record {where}at offset {d['offset']}: {d['error']}")
    for f in s.get("frame_list", []):
        print(f"  frame {f['frame_index']:6d} {'K' if f['keyframe'] else ' '} {f['bytes']:9d} bytes at {f['offset']}"
              + ("  DAMAGED" if f.get("damaged") else ""))
    return 0


def cmd_export_mp4(args) -> int:
    from ..codec.mp4 import export_mp4

    input_file(args.recording)
    rung = check_rung(args.recording, args.rung)
    output_path(args.output, folder=True, force=True)
    res = export_mp4(args.recording, args.output, rung=rung)
    print(f"exported {res['frames']} frames: " + ", ".join(res["files"]))
    return 0


def cmd_import_mp4(args) -> int:
    from ..codec.mp4 import import_mp4

    output_path(args.output, can_force=False)
    res = import_mp4(args.folder, args.output)
    print(f"imported {res['frames']} frames into {args.output}")
    return 0
