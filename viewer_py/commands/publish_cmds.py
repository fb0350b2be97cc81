"""``tele360 publish REC.t360 -o DIR``: a folder to upload as it is to any static file host
(docs/PUBLISH.md): the recording and its renditions (and, for a bitrate ladder, one
recording per rung: the browser plays frame records, never ladder records), their indexes,
``manifest.json`` (viewer_py/format/manifest.py), ``poster.png``, the browser player
(``player/``: web/ and the WGSL shaders) and an ``index.html`` that plays it."""
from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

from ..assets import shaders_dir, web_dir
from ..cli import CLIError, UsageError, input_file, output_path
from ..format.ladder import rungs_of, single_rung_header
from ..format.manifest import LAYOUTS, build_manifest, check_manifest, stream_entry
from ..format.recording import RecordingError, RecordingReader, RecordingWriter, index_path
from ..format.records import RecordError, split_ladder, verify_frame
from ..format.renditions import check_aligned, rendition_files
from ..render.cameras_spec import CameraSpecError, parse_camera_spec
from .render_cmds import default_size

PLAYER_DIR = "player"  # the copy of web/ and shaders/wgsl inside the published folder
SEGMENTS_DIR = "segments"


def register(sub) -> None:
    p = sub.add_parser(
        "publish", help="write a folder that plays a recording from any static file host",
        description="Write DIR with the recording (its renditions, one file per ladder rung), its index, "
                    "manifest.json, poster.png, the browser player and index.html: upload DIR as it is "
                    "(GitHub Pages, S3, a CDN, python -m http.server). docs/PUBLISH.md.")
    p.add_argument("recording", help="the recording (.t360; its renditions NAME.CODEC.t360 are found beside it)")
    p.add_argument("-o", "--output", required=True, help="folder to write (new or empty)")
    p.add_argument("--layout", choices=LAYOUTS, default="ranges",
                   help="ranges: players read GOPs by HTTP Range from the one recording file (default); "
                        "segments: every GOP is also a file of its own, for hosts without Range support")
    p.add_argument("--poster-frame", type=int, default=None, help="frame index of the poster (default: the first)")
    p.add_argument("--camera", default=None,
                   help="camera of the poster and the player's start (view:I or orbit:AZ,EL[,DIST]; default view:0)")
    p.add_argument("--title", default=None, help="the page title (default: the recording's name)")
    p.add_argument("--force", action="store_true", help="write into a folder that is not empty")
    p.set_defaults(handler=cmd_publish)


def _clean_copy(reader: RecordingReader, dest: Path, rung: int | None = None) -> None:
    """``reader``'s records, each verified, into a fresh recording (its sound too; a torn tail is left out;
    a damaged record is refused: a browser would stop at it). ``rung``: cut that rung's frame
    records out of a ladder recording's ladder records."""
    header = reader.header if rung is None else single_rung_header(reader.header, rung)
    if reader.report.damaged or reader.index_report.damaged_rows:
        where = ", ".join(f"offset {o}: {why}" for o, why in reader.report.damaged[:3]) or \
            f"rows {reader.index_report.damaged_rows[:3]}"
        raise CLIError(f"{reader.path} has damaged records ({where}): a player would stop there; "
                       "repair it first (tele360 inspect lists them)")
    for old in (dest, index_path(dest)):  # --force: a writer would append to an old file
        old.unlink(missing_ok=True)
    with RecordingWriter(dest, header, fsync_keyframes=False) as w:
        for i in range(len(reader)):
            raw = reader.raw_at(i)
            try:
                verify_frame(raw, reader.max_payload)
            except RecordError as e:
                raise CLIError(f"{reader.path}: frame record {i} is damaged ({e}): repair the recording first") from None
            for sound in reader.audio_before(i):  # (before its frame, where a player finds it)
                w.append(sound)
            w.append(raw if rung is None else split_ladder(raw)[rung])
        for sound in reader.audio_before(len(reader)):
            w.append(sound)


def _write_segments(out: Path, rel: str, entry: dict) -> None:
    """The segments layout: the header and every GOP of the stream at ``rel`` as files of
    their own (the same bytes as its ranges), named in the manifest rows."""
    data = (out / rel).read_bytes()
    seg = Path(SEGMENTS_DIR) / Path(rel).name.removesuffix(".t360")
    (out / seg).mkdir(parents=True, exist_ok=True)
    h = entry["header"]
    (out / seg / "header.t360").write_bytes(data[h["offset"]:h["offset"] + h["length"]])
    h["url"] = (seg / "header.t360").as_posix()
    for row in entry["keyframes"]:
        name = seg / f"gop{row['frame']:08d}.t360"
        (out / name).write_bytes(data[row["offset"]:row["offset"] + row["length"]])
        row["url"] = name.as_posix()


def _copy_player(out: Path) -> list[str]:
    """web/ and shaders/wgsl/ into DIR/player/ (the player resolves its shaders relative to
    its own modules: player/web/gpu/../../shaders/wgsl)."""
    dest = out / PLAYER_DIR
    shutil.copytree(web_dir(), dest / "web", dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("*.html", "README.md", "__pycache__"))
    shutil.copytree(shaders_dir() / "wgsl", dest / "shaders" / "wgsl", dirs_exist_ok=True)
    return [f"{PLAYER_DIR}/web/", f"{PLAYER_DIR}/shaders/wgsl/"]


def index_html(title: str, camera: str | None) -> str:
    """The published page: one <tele360-player> filling the window (web/player.js)."""
    cam = f' camera="{html.escape(camera)}"' if camera else ""
    return f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<link rel="icon" href="{PLAYER_DIR}/web/favicon.svg" type="image/svg+xml">
<style>
  html, body {{ margin: 0; height: 100%; background: #000; color: #eee; font-family: system-ui, sans-serif; }}
  tele360-player {{ display: block; width: 100%; height: 100%; }}
</style>
<script type="module" src="{PLAYER_DIR}/web/player.js"></script>
</head>
<body>
<tele360-player src="manifest.json" poster="poster.png" autoplay loop controls{cam}>
  <noscript><img src="poster.png" alt="{html.escape(title)}"></noscript>
</tele360-player>
</body>
</html>
"""


def cmd_publish(args) -> int:
    from ..viewer import snapshot

    src = input_file(args.recording)
    out = output_path(args.output, force=args.force, folder=True, what="publish")
    try:
        camera = args.camera or "view:0"
        spec = parse_camera_spec(camera)
    except CameraSpecError as e:
        raise UsageError(str(e)) from None
    try:
        files = rendition_files(src)
        readers = {c: RecordingReader(p) for c, p in files.items()}
    except RecordingError as e:
        raise CLIError(str(e)) from None
    try:
        check_aligned(readers)
        primary = next(iter(readers.values()))
        if len(primary) == 0:
            raise CLIError(f"{src} holds no frames: nothing to publish")
        out.mkdir(exist_ok=True)
        name = src.name.removesuffix(".t360")
        n_rungs = len(rungs_of(primary.header)) if "ladder" in (primary.header.extra or {}) else 0
        streams, written = [], []
        for codec, reader in readers.items():
            own = files[codec].name
            _clean_copy(reader, out / own)
            written += [own, own + ".idx"]
            playable = [(r, own.removesuffix(".t360") + f".rung{r}.t360") for r in range(n_rungs)] or [(None, own)]
            for rung, rel in playable:
                if rung is not None:
                    _clean_copy(reader, out / rel, rung)
                    written += [rel, rel + ".idx"]
                with RecordingReader(out / rel) as r:
                    entry = stream_entry(r, rel, rung=rung)
                if args.layout == "segments":
                    _write_segments(out, rel, entry)
                streams.append(entry)
        poster_frame = args.poster_frame if args.poster_frame is not None else int(primary.frame_indices[0])
        if poster_frame not in set(int(f) for f in primary.frame_indices):
            raise UsageError(f"--poster-frame {poster_frame}: the recording has frames "
                             f"{int(primary.frame_indices[0])}..{int(primary.frame_indices[-1])}")
        size = default_size(spec, primary.header, None)
        img = snapshot(out / streams[0]["url"], frame=poster_frame, camera=camera, size=size, path=out / "poster.png")
        poster = {"url": "poster.png", "frame": poster_frame, "camera": camera,
                  "width": int(img.shape[1]), "height": int(img.shape[0])}
        written += ["poster.png", "index.html", "manifest.json"] + _copy_player(out)
        manifest = check_manifest(build_manifest(name, streams, primary, layout=args.layout, poster=poster,
                                                 camera=args.camera, files=written))
        (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
        (out / "index.html").write_text(index_html(args.title or name, args.camera))
    except RecordingError as e:
        raise CLIError(str(e)) from None
    finally:
        for r in readers.values():
            r.close()
    total = sum(s["bytes"] for s in streams)
    print(f"published {src.name} to {out}: {manifest['frames']} frames, {len(streams)} stream(s) "
          f"({', '.join(manifest['codecs'])}; {total / 1e6:.2f} MB), layout {args.layout}; "
          f"serve {out} from any static host and open index.html")
    return 0
