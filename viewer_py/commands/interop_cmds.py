"""``tele360 import-ply | import-glb | import | export-ply | export-glb``: trained splat
scenes and 4D sequences in, recording frames out (viewer_py/interop.py, docs/VIEWER.md)."""
from __future__ import annotations

from pathlib import Path

from ..cli import input_file, output_path
from ..codec.defaults import DEFAULT_QP
from .format_cmds import rungs_type
from .audio_opts import add_audio_arguments, apply_audio, load_audio_option

UP_CHOICES = ["x", "y", "z", "-x", "-y", "-z"]


def _import_args(p, what: str, up_help: str) -> None:
    p.add_argument("inputs", nargs="+", metavar="SCENE",
                   help=f"{what} file(s), a folder of them, or a quoted glob ('frames/*.ply'): one file is a "
                        "static scene, several are a sequence (one frame per file, natural name order)")
    p.add_argument("-o", "--output", required=True, help="recording file to write (.t360); must not exist")
    p.add_argument("--views", type=int, default=4, help="number of tiles / virtual ring cameras (default 4)")
    p.add_argument("--size", type=int, default=None,
                   help="tile size S, even (default: the smallest that fits; anchored: +5%% headroom)")
    p.add_argument("--frames", type=int, default=1, help="one scene: frames to write, all the same (default 1)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--gop", type=int, default=30, help="frames per GOP (default 30)")
    p.add_argument("--codec", default="hevc", choices=["hevc", "vp9", "av1"], help="video codec (default hevc)")
    p.add_argument("--qp", type=int, default=DEFAULT_QP, help="LSB quantizer 0..51, 0 = lossless (default %(default)s, as tele360 encode)")
    p.add_argument("--rungs", type=rungs_type, default=None, metavar="QP,QP,...",
                   help="write a bitrate ladder instead of --qp, as tele360 encode --rungs (docs/FORMAT.md 5.3)")
    p.add_argument("--up", default="y", choices=UP_CHOICES, help=up_help)
    p.add_argument("--layout", default="auto", choices=["auto", "sequence", "anchored", "frame"],
                   help="sequence: one Morton order over one grid for all frames; anchored: that grid with "
                        "regions anchored to the same pixels (fewer bits for static content, more for motion); "
                        "frame: each frame laid out alone; auto (default): frame for one file, sequence for several")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    add_audio_arguments(p)


def register(sub) -> None:
    p = sub.add_parser(
        "import-ply", help="pack a 3DGS scene or a sequence of them (INRIA PLY) into a recording",
        description="Lay the Gaussians of INRIA 3DGS PLY files into Gaussian-map tiles (Morton order, N views of "
                    "S x S slots) with a ring of virtual cameras and encode them: one file is a static scene "
                    "(repeated --frames times), several a 4D sequence played at --fps. f_rest is ignored.")
    _import_args(p, "INRIA 3DGS .ply", "the scene's up axis, for the ring of virtual cameras (default y; z for "
                                        "z-up scenes, --up=-y for COLMAP-trained ones)")
    p.set_defaults(handler=cmd_import, formats=(".ply",), source="import-ply")

    p = sub.add_parser(
        "import-glb", help="pack glTF KHR_gaussian_splatting splats (one file or a sequence) into a recording",
        description="Read .glb/.gltf files with KHR_gaussian_splatting POINTS primitives (node transforms applied; "
                    "higher SH degrees ignored) and encode them as import-ply does.")
    _import_args(p, ".glb / .gltf", "up axis for the virtual cameras (default y: glTF is y-up)")
    p.set_defaults(handler=cmd_import, formats=(".glb", ".gltf"), source="import-glb")

    p = sub.add_parser(
        "import", help="pack splats of any supported format (.ply .glb .spz .sog .splat .ksplat .lcc ...)",
        description="As import-ply, for any format: .ply and .glb/.gltf are read here; .spz, .sog, .splat, .ksplat, "
                    ".lcc and .compressed.ply are converted to PLY by @playcanvas/splat-transform (node; "
                    "installed by scripts/install.sh --tests).")
    _import_args(p, "splat scene", "the scene's up axis (default y)")
    p.set_defaults(handler=cmd_import, formats=None, source="import")

    p = sub.add_parser(
        "export-ply", help="write one frame of a recording as an INRIA 3DGS PLY",
        description="Decode one frame and write its Gaussians as a binary INRIA 3DGS PLY (f_dc colours, "
                    "logit opacities, log scales, wxyz rotations; no f_rest), which other splat tools open.")
    p.add_argument("recording")
    p.add_argument("--frame", type=int, default=None, help="frame index (default: the first frame)")
    p.add_argument("-o", "--output", required=True, help="PLY file to write")
    p.add_argument("--normals", action="store_true", help="also write zero nx, ny, nz (as the reference's save_ply)")
    p.set_defaults(handler=cmd_export_ply)

    p = sub.add_parser(
        "export-glb", help="write one frame of a recording as glTF (KHR_gaussian_splatting)",
        description="Decode one frame and write a GLB with one KHR_gaussian_splatting POINTS primitive (linear "
                    "scales and opacities, xyzw rotations, SH degree 0, COLOR_0 fallback), y-up as glTF wants.")
    p.add_argument("recording")
    p.add_argument("--frame", type=int, default=None, help="frame index (default: the first frame)")
    p.add_argument("-o", "--output", required=True, help="GLB file to write")
    p.add_argument("--up", default=None, choices=UP_CHOICES,
                   help="the recording's up axis, rotated onto glTF's +y (default: the one import-ply recorded, else y)")
    p.set_defaults(handler=cmd_export_glb)


def cmd_import(args) -> int:
    from ..interop import ALL_FORMATS, import_scenes

    output_path(args.output, can_force=False)
    pcm = load_audio_option(args)
    s = import_scenes(args.inputs, args.output, formats=args.formats or ALL_FORMATS, views=args.views,
                      size=args.size, frames=args.frames, fps=args.fps, up=args.up, codec=args.codec,
                      qp=args.qp, gop=args.gop, layout=args.layout, progress=not args.no_progress,
                      source=args.source, rungs=args.rungs)
    what = f"{s['files']} files as {s['frames']} frames" if s["files"] > 1 else f"{s['frames']} frame(s)"
    print(f"{args.output}: {s['gaussians']} Gaussians{' (largest frame)' if s['files'] > 1 else ''} in "
          f"{s['views']} tiles of {s['tile']}x{s['tile']}, {what}, {s['layout']} layout, "
          f"{s['codec']} via {s['encoder']} QP {s['qp']}{' (lossless)' if s['qp'] == 0 else ''}"
          f"{f' (rung 0 of a ladder of {n} rungs)' if (n := s['rungs']) else ''}, "
          f"{s['bytes'] / 1e6:.2f} MB, {s['mbit_per_s']:.2f} Mbit/s at {args.fps:g} fps, "
          f"orbit target ({', '.join(f'{v:.4g}' for v in s['target'])})")
    apply_audio(args, pcm, [Path(args.output)], args.source)
    return 0


def cmd_export_ply(args) -> int:
    from ..interop import export_ply

    input_file(args.recording)
    output_path(args.output, force=True)
    n = export_ply(args.recording, args.output, args.frame, normals=args.normals)
    print(f"{args.output}: {n} Gaussians")
    return 0


def cmd_export_glb(args) -> int:
    from ..interop import export_glb

    input_file(args.recording)
    output_path(args.output, force=True)
    r = export_glb(args.recording, args.output, args.frame, up=args.up)
    print(f"{args.output}: {r['gaussians']} Gaussians of frame {r['frame']}, up {r['up']} -> glTF +y")
    return 0
