"""Bring your own splats: trained 3DGS scenes and sequences of them in, recording frames out
(``tele360 import-ply | import-glb | import | export-ply | export-glb``; docs/VIEWER.md
"import-ply" and "play your 4D splats", docs/FORMAT.md section 9).

Formats read here: INRIA PLY (viewer_py/format/ply.py) and glTF KHR_gaussian_splatting
(viewer_py/format/gltf.py). Others (.spz, .sog, .splat, .ksplat, .lcc, .compressed.ply) are
converted to PLY by @playcanvas/splat-transform (viewer_py/node_tools.py), the well-kept
reader of all of them; there is no maintained Python reader of SOG, and PyPI ``spz`` is a
0.0.1 release.

One input file is a static scene (laid out by layout.gaussians_to_maps and repeated
``frames`` times). Several (a folder, a glob, a list) are a 4D sequence, one frame per file in
natural name order (frame_2 before frame_10), laid out on one Morton grid for the whole
sequence (layout.SequenceLayout), with quantization ranges
fixed for the whole stream. Frames are streamed, one in memory at a time: the survey reads
every file once (twice for "anchored": bounds, then cells), the encoder once more. A file that
fails to parse stops the import during the survey, before anything is written, naming the
file and the reason.
"""
from __future__ import annotations

import glob
import os
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from .format.gaussians import Gaussians
from .codec.defaults import DEFAULT_QP

NATIVE = (".ply", ".glb", ".gltf")
CONVERTED = (".compressed.ply", ".spz", ".sog", ".splat", ".ksplat", ".lcc")
ALL_FORMATS = NATIVE + CONVERTED
LAYOUTS = ("auto", "sequence", "anchored", "frame")


class SceneError(ValueError):
    """An input scene or sequence cannot be imported; the message names the file and why."""


def scene_format(path: Path) -> str:
    """The format key of a file name (".compressed.ply", ".ply", ".glb", ...), or ""."""
    name = path.name.lower()
    for suffix in sorted(ALL_FORMATS, key=len, reverse=True):
        if name.endswith(suffix):
            return suffix
    return ""


def _is_compressed_ply(path: Path) -> bool:
    """PlayCanvas compressed PLYs also end in .ply: they have a 'chunk' element."""
    with open(path, "rb") as f:
        head = f.read(4096)
    return head.startswith(b"ply") and b"element chunk " in head.split(b"end_header")[0]


def needs_conversion(path: Path) -> bool:
    """True for the formats read through splat-transform."""
    fmt = scene_format(path)
    return fmt in CONVERTED or (fmt == ".ply" and path.exists() and _is_compressed_ply(path))


def converted_name(original: Path) -> str:
    """How errors and warnings name a file read through splat-transform's PLY of it."""
    return f"{original} (as converted by splat-transform)"


def read_scene(path: str | os.PathLike) -> Gaussians:
    """Any supported scene file -> Gaussians (splat-transform for the converted formats).
    Only regular files are read. The converter's output is checked as any PLY is (counts
    against the bytes, NaN/Inf and implausible values: viewer_py/format/scene_input.py),
    with errors naming the original file."""
    from .format.gltf import read_glb
    from .format.ply import read_ply
    from .format.scene_input import open_regular_file

    path = Path(path)
    os.close(open_regular_file(path, SceneError, "scene file")[0])  # (before the converter reads it)
    if needs_conversion(path):
        from .node_tools import splat_transform

        with tempfile.TemporaryDirectory(prefix="tele360-import-") as tmp:
            return read_ply(splat_transform(path, Path(tmp) / "scene.ply"), source=converted_name(path))
    fmt = scene_format(path)
    if fmt == ".ply":
        return read_ply(path)
    if fmt in (".glb", ".gltf"):
        return read_glb(path)
    raise SceneError(f"{path}: unknown scene format (expected one of {', '.join(ALL_FORMATS)})")


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def list_scenes(inputs, formats=ALL_FORMATS) -> list[Path]:
    """Input arguments (files, folders, glob patterns) -> the scene files, each argument's in
    natural name order. A folder contributes its files of one format."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    out: list[Path] = []
    for arg in inputs:
        p = Path(arg)
        if p.is_dir():
            files = [f for f in p.iterdir() if f.is_file() and scene_format(f) in formats]
            kinds = {scene_format(f) for f in files}
            if not files:
                raise SceneError(f"{p}: no scene files ({', '.join(formats)}) in the folder")
            if len(kinds) > 1:
                raise SceneError(f"{p}: the folder mixes formats ({', '.join(sorted(kinds))}): "
                                 "a sequence is one format; pass a glob such as '{p}/*.ply'")
            out += sorted(files, key=_natural_key)
        elif p.exists():
            out.append(p)
        elif glob.has_magic(str(arg)):
            files = [Path(f) for f in glob.glob(str(arg)) if Path(f).is_file()]
            if not files:
                raise SceneError(f"{arg}: the pattern matches no file")
            out += sorted(files, key=_natural_key)
        else:
            raise FileNotFoundError(f"{arg}: no such file or folder")
    bad = [f for f in out if scene_format(f) not in formats]
    if bad:
        raise SceneError(f"{bad[0]}: not a {' / '.join(formats)} file")
    return out


def _read_frame(path: Path, i: int, n: int, original: Path | None = None) -> Gaussians:
    """Frame ``i`` of ``n``: the scene at ``path``, or the converter's PLY of ``original``."""
    from .format.ply import read_ply

    name = original or path
    try:
        g = read_ply(path, source=converted_name(original)) if original else read_scene(path)
    except FileNotFoundError:
        raise
    except ValueError as e:
        msg = str(e)
        raise SceneError(f"frame {i} of {n} ({name.name}): {msg if str(name) in msg else f'{name}: {msg}'}") from None
    if len(g) == 0:
        raise SceneError(f"frame {i} of {n} ({name.name}): {name}: no Gaussians")
    return g


def import_scenes(inputs, out_path: str | os.PathLike, *, formats=ALL_FORMATS, views: int = 4,
                  size: int | None = None, frames: int = 1, fps: float = 30.0, up: str = "y",
                  codec: str = "hevc", qp: int = DEFAULT_QP, gop: int = 30, layout: str = "auto",
                  progress: bool = False, source: str = "import", rungs=None, **encoder_kwargs) -> dict:
    """Scene files (see list_scenes) -> one recording; returns a summary dict. ``layout``
    (viewer_py/format/layout.py): "sequence" (one Morton order over one grid for all
    frames), "anchored" (that grid with regions anchored to slots), "frame" (each frame laid
    out on its own), "auto" (one file: frame; several: sequence). ``frames`` repeats a
    single scene. ``qp=0`` is lossless (the Gaussians then differ from the files only by the
    16/8-bit quantization); ``rungs`` (LSB QPs or (QP, downsample) pairs, best first,
    instead of ``qp``): a bitrate ladder (docs/FORMAT.md 5.3). The header's ``extra``
    records the source, the count, the scene centre (``target``, the orbit target), ``up``
    and the layout (and ``ladder``)."""
    from tqdm import tqdm

    from .codec.ladder import make_encoder
    from .format.layout import SequenceLayout, SequenceSurvey, gaussians_to_maps, up_frame
    from .format.recording import RecordingWriter
    from .format.scene_input import open_regular_file

    out = Path(out_path)
    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new file name (recordings are never overwritten)")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if not 0 < fps <= 240:
        raise ValueError(f"fps must be in (0, 240], got {fps}")
    up_frame(up)  # validates the axis name
    files = list_scenes(inputs, formats)
    n = len(files)
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if n > 1 and frames != 1:
        raise ValueError(f"--frames repeats one scene; {n} files are a sequence of {n} frames")
    if layout == "auto":
        layout = "sequence" if n > 1 else "frame"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tele360-import-") as tmp:
        names = [f.name for f in files]
        originals: list[Path | None] = [None] * n  # the file a converted PLY was made from
        for i, f in enumerate(files):
            os.close(open_regular_file(f, SceneError, "scene file")[0])  # (nothing reads a FIFO or device)
        if any(needs_conversion(f) for f in files):  # once, not in every pass
            from .node_tools import splat_transform

            conv = []
            for i, f in enumerate(tqdm(files, desc="converting", unit="file", disable=not progress)):
                if not needs_conversion(f):
                    conv.append(f)
                    continue
                try:
                    conv.append(splat_transform(f, Path(tmp) / f"{i:06d}.ply"))
                except ValueError as e:
                    raise SceneError(f"frame {i} of {n} ({f.name}): {e}") from None
                originals[i] = f
            files = conv

        survey = SequenceSurvey()
        for i, f in enumerate(tqdm(files, desc="surveying", unit="frame", disable=not progress or n == 1)):
            survey.add_bounds(_read_frame(f, i, n, originals[i]))
        seq = None
        if layout in ("sequence", "anchored"):
            if layout == "anchored":
                for i, f in enumerate(tqdm(files, desc="surveying cells", unit="frame", disable=not progress or n == 1)):
                    survey.add_cells(_read_frame(f, i, n, originals[i]))
            seq = SequenceLayout(survey, views, size, up, anchored=layout == "anchored")
            s, cameras = seq.size, seq.cameras
        else:
            from .format.layout import ring_cameras, tile_size_for

            s = tile_size_for(survey.max_count, views) if size is None else int(size)
            centre, radius = survey.centre_radius()
            cameras = ring_cameras(views, s, centre, radius, up)
        if n > 1:
            encoder_kwargs.setdefault("ranges", survey.ranges())  # one set of ranges: stable codes
        else:
            encoder_kwargs.setdefault("range_margin", 0.0)  # a static scene never leaves its box
        rate = dict(qp=qp) if rungs is None else dict(rungs=rungs)
        enc = make_encoder(views, s, s, fps=fps, codec=codec, gop=gop, profile="ply", **rate, **encoder_kwargs)
        centre, radius = survey.centre_radius()
        ladder = {"ladder": enc.header.extra["ladder"]} if rungs is not None else {}
        enc.header.extra = {**ladder,
            "source": source, "file": names[0], "files": n, "gaussians": survey.max_count,
            "target": [float(v) for v in centre], "radius": radius, "up": up,
            "layout": {"sequence": "morton-sequence", "anchored": "morton-sequence-anchored"}.get(
                layout, "morton3d-to-morton2d"),
        }
        total = n * frames
        with RecordingWriter(out, enc.header) as w:
            g = None
            for k in tqdm(range(total), desc="encoding", unit="frame", disable=not progress):
                if n > 1 or g is None:
                    g = _read_frame(files[k], k, n, originals[k]) if n > 1 else _read_frame(files[0], 0, 1, originals[0])
                    maps, _ = (seq.maps(g, k, k / fps) if seq
                               else gaussians_to_maps(g, views, s, up, k, k / fps, cameras=cameras))
                    maps.validate()
                maps.frame_index, maps.timestamp = k, k / fps
                for rec in enc.encode(maps):
                    w.append(rec)
            for rec in enc.flush():
                w.append(rec)
    size_b = out.stat().st_size
    secs = time.perf_counter() - t0
    return {"gaussians": survey.max_count, "files": n, "views": views, "tile": s, "frames": total,
            "bytes": size_b, "seconds": secs, "frames_per_s": total / secs if secs else 0.0,
            "mbit_per_s": 8 * size_b / (total / fps) / 1e6, "codec": enc.header.codec,
            "encoder": enc.header.encoder, "qp": qp if rungs is None else enc.header.lsb_qp,
            "rungs": None if rungs is None else len(enc.header.extra["ladder"]), "target": [float(v) for v in centre], "layout": layout,
            "fill": survey.max_count / (views * s * s)}


def frame_and_header(source, frame: int | None):
    from .viewer import Source, open_source

    own = not isinstance(source, Source)
    src = open_source(source) if own else source
    try:
        fr = src.frame(frame)
        return fr, src.header, str(src.name)
    finally:
        if own:
            src.close()


def export_ply(source, out_path: str | os.PathLike, frame: int | None = None, normals: bool = False) -> int:
    """Write one decoded frame as an INRIA 3DGS PLY (f_rest absent); returns the count."""
    from .format.ply import write_ply

    fr, _, name = frame_and_header(source, frame)
    g = fr.gaussians()
    write_ply(out_path, g, normals=normals, comment=f"tele360 frame {fr.frame_index} of {Path(name).name}")
    return len(g)


def export_glb(source, out_path: str | os.PathLike, frame: int | None = None, up: str | None = None) -> dict:
    """Write one decoded frame as a glTF binary with KHR_gaussian_splatting. glTF is y-up:
    the recording's up axis (``up``, default the header's ``extra.up``, else y, the project's
    convention) is rotated onto +y. Returns {"gaussians", "up", "frame"}."""
    from .format.gltf import write_glb
    from .format.layout import up_frame

    fr, header, _ = frame_and_header(source, frame)
    up = up or dict(header.extra or {}).get("up") or "y"
    rot = up_frame(up)
    g = fr.gaussians()
    write_glb(out_path, g, up_rotation=None if np.allclose(rot, np.eye(3)) else rot)
    return {"gaussians": len(g), "up": up, "frame": fr.frame_index}
