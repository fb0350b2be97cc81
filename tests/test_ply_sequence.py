"""4D splats: a folder / glob of per-frame 3DGS PLYs -> one multi-frame recording
(``tele360 import-ply`` on several files, viewer_py/interop.py, the sequence layouts of
viewer_py/format/layout.py). Frames are "independently trained": the tiny synthetic performer,
each frame's Gaussians shuffled and 90..100% of them kept, so no row of one file matches a row
of the next."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from viewer_py.format.gaussians import Gaussians
from viewer_py.format.layout import SequenceLayout, SequenceSurvey, gaussians_to_maps
from viewer_py.format.ply import read_ply, write_ply

from tests.support.cli import cli, load_png

FRAME_NUMBERS = [8, 9, 10, 11, 12]  # unpadded names: natural order puts frame_10 after frame_9
FPS = 12.0


def _retrained(g: Gaussians, rng) -> Gaussians:
    keep = rng.permutation(len(g))[:int(len(g) * rng.uniform(0.9, 1.0))]
    return g.subset(keep)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    from viewer_py.synth.performer import SyntheticPerformer

    d = tmp_path_factory.mktemp("seq") / "frames"
    d.mkdir()
    perf, rng = SyntheticPerformer("tiny"), np.random.default_rng(0)
    for k, n in enumerate(FRAME_NUMBERS):
        write_ply(d / f"frame_{n}.ply", _retrained(Gaussians.from_maps(perf.frame(k)), rng))
    return d


def _files(seq_dir):
    return [seq_dir / f"frame_{n}.ply" for n in FRAME_NUMBERS]


def _expected(files, anchored: bool, views=4):
    """What each decoded frame must hold: the file's Gaussians in the layout's slot order."""
    sv = SequenceSurvey()
    gs = [read_ply(f) for f in files]
    for g in gs:
        sv.add_bounds(g)
    for g in gs:
        sv.add_cells(g)
    lay = SequenceLayout(sv, views, None, "y", anchored=anchored)
    return [g.subset(lay.maps(g)[1]) for g in gs], sv


def _check_frame(src: Gaussians, dec: Gaussians, ext, what):
    assert len(src) == len(dec), what
    assert (np.abs(src.positions - dec.positions) <= ext / 65279 + 1e-6).all(), what
    assert np.abs(np.log(src.scales / dec.scales)).max() < 0.03, what
    assert np.abs(src.colors - dec.colors).max() <= 0.5 / 255 + 1e-6, what
    assert np.abs(src.opacities - dec.opacities).max() <= 0.5 / 255 + 1e-6, what


def test_import_ply_folder_is_one_multi_frame_recording(seq_dir, tmp_path, artifacts_dir):
    from PIL import Image

    from viewer_py.format.recording import RecordingReader
    from viewer_py.render.reference import psnr, render_reference
    from viewer_py.viewer import open_source, resolve_camera

    rec = tmp_path / "seq.t360"
    r = cli("import-ply", str(seq_dir), "-o", str(rec), "--qp", "0", "--fps", str(FPS), "--gop", "3")
    assert "5 files as 5 frames, sequence layout" in r.stdout
    assert "surveying" in r.stderr and "encoding" in r.stderr  # the progress bars
    with RecordingReader(rec) as rr:
        h = rr.header
        assert len(rr) == 5 and h.fps == FPS and h.extra["files"] == 5
        assert h.extra["layout"] == "morton-sequence" and h.extra["file"] == "frame_8.ply"
        keys = [bool(row["flags"] & 1) for row in rr.index]
    assert keys == [True, False, False, True, False]  # GOP 3, ranges fixed: no forced keyframes
    want, sv = _expected(_files(seq_dir), anchored=False)
    ext = sv.hi - sv.lo
    with open_source(rec) as src:
        for k, fr in enumerate(src):
            assert fr.frame_index == k and abs(fr.record.timestamp - k / FPS) < 1e-6
            _check_frame(want[k], fr.gaussians(), ext, f"frame {k} (frame_{FRAME_NUMBERS[k]}.ply)")
        fr = src.frame(3)
    # a snapshot of an imported frame matches the reference rasterizer of that file's Gaussians
    out = tmp_path / "f3.png"
    cli("snapshot", str(rec), "--frame", "3", "--camera", "view:1", "--size", "96", "-o", str(out))
    img = load_png(out)
    _, alpha, ref = render_reference(read_ply(_files(seq_dir)[3]), resolve_camera("view:1", fr, (96, 96)))
    assert (alpha > 0.5).mean() > 0.05
    assert psnr(img, ref) >= 40
    Image.fromarray(np.concatenate([ref, img], axis=1)).save(artifacts_dir / "ply_sequence_f3.png")


def test_glob_and_layouts(seq_dir, tmp_path):
    """A quoted glob; --layout anchored and frame hold the same Gaussians per frame."""
    from viewer_py.viewer import open_source

    counts = [len(read_ply(f)) for f in _files(seq_dir)]
    for layout in ("anchored", "frame"):
        rec = tmp_path / f"{layout}.t360"
        r = cli("import-ply", str(seq_dir / "frame_*.ply"), "-o", str(rec), "--layout", layout, "--qp", "0",
                "--no-progress")
        assert f"{layout} layout" in r.stdout
        with open_source(rec) as src:
            assert [len(fr) for fr in src] == counts, layout
    want, sv = _expected(_files(seq_dir), anchored=True)
    with open_source(tmp_path / "anchored.t360") as src:
        _check_frame(want[2], src.frame(2).gaussians(), sv.hi - sv.lo, "anchored frame 2")


def test_bad_frame_is_named_and_nothing_is_written(seq_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(seq_dir, bad)
    data = (bad / "frame_10.ply").read_bytes()
    (bad / "frame_10.ply").write_bytes(data[:len(data) // 2])
    out = tmp_path / "x.t360"
    r = cli("import-ply", str(bad), "-o", str(out), check=False)
    assert r.returncode == 1
    assert "frame 2 of 5 (frame_10.ply)" in r.stderr and "truncated" in r.stderr, r.stderr
    assert not out.exists()
    r = cli("import-ply", str(seq_dir), "-o", str(out), "--frames", "3", check=False)
    assert r.returncode == 1 and "--frames repeats one scene" in r.stderr
    (bad / "frame_10.ply").write_bytes(data)
    (bad / "frame_13.glb").write_bytes(b"glTF")
    r = cli("import", str(bad), "-o", str(out), check=False)
    assert r.returncode == 1 and "mixes formats" in r.stderr
    r = cli("import-ply", str(tmp_path / "nothing_*.ply"), "-o", str(out), check=False)
    assert r.returncode == 1 and "matches no file" in r.stderr


def test_anchored_layout_keeps_shared_gaussians_on_their_pixels(test_assets):
    """Two re-trainings of the donut (97% and 91% of its Gaussians): the anchored layout puts
    a Gaussian both keep on (nearly) the same pixel in both frames; the per-frame and the
    plain sequence layouts do not (neighbours shift along the Morton curve)."""
    g = read_ply(test_assets / "donut_3dgs.ply")
    rng = np.random.default_rng(0)
    subs = [np.sort(rng.permutation(len(g))[:int(len(g) * f)]) for f in (0.97, 0.91)]
    frames = [g.subset(s) for s in subs]
    sv = SequenceSurvey()
    for f in frames:
        sv.add_bounds(f)
    for f in frames:
        sv.add_cells(f)
    s = 112

    def pixels(maps, order, rows):
        out = np.full(len(g), -1)
        out[rows[order]] = np.nonzero(maps.mask.reshape(-1))[0]
        return out

    within = {}
    for name in ("frame", "sequence", "anchored"):
        px = []
        for f, rows in zip(frames, subs):
            if name == "frame":
                maps, order = gaussians_to_maps(f, 4, s, "z")
            else:
                maps, order = SequenceLayout(sv, 4, s, "z", anchored=name == "anchored").maps(f)
            maps.validate()
            assert maps.n_valid == len(f)
            px.append(pixels(maps, order, rows))
        both = (px[0] >= 0) & (px[1] >= 0)
        a, b = px[0][both], px[1][both]
        same_tile = a // (s * s) == b // (s * s)
        dist = np.hypot((a % (s * s)) // s - (b % (s * s)) // s, a % s - b % s)
        within[name] = float((same_tile & (dist <= 2)).mean())
    assert within["anchored"] > 0.9, within
    assert within["frame"] < 0.05 and within["sequence"] < 0.05, within
    with pytest.raises(ValueError, match="do not fit"):  # a frame larger than any surveyed
        SequenceLayout(sv, 4, 106, "z").maps(g)


def test_import_glb_sequence(seq_dir, tmp_path):
    """The same frames as glTF files (written by write_glb): import-glb on the folder gives
    the frames the PLY sequence gives."""
    from viewer_py.format.gltf import write_glb
    from viewer_py.viewer import open_source

    glbs = tmp_path / "glb"
    glbs.mkdir()
    for f in _files(seq_dir)[:3]:
        write_glb(glbs / f.with_suffix(".glb").name, read_ply(f))
    rec = tmp_path / "glb.t360"
    r = cli("import-glb", str(glbs), "-o", str(rec), "--qp", "0", "--no-progress")
    assert "3 files as 3 frames, sequence layout" in r.stdout
    want, sv = _expected(_files(seq_dir)[:3], anchored=False)
    with open_source(rec) as src:
        assert src.header.extra["source"] == "import-glb" and src.header.extra["file"] == "frame_8.glb"
        for k, fr in enumerate(src):
            _check_frame(want[k], fr.gaussians(), sv.hi - sv.lo, f"glb frame {k}")


def test_the_top_rung_keeps_the_speck_goal_on_a_real_capture(tmp_path):
    """A real 3DGS capture (tests/assets/donut_3dgs.ply) moved a little per frame, imported as
    a sequence with a ladder: rung 0 (LSB QP 24) keeps fewer than 1 in 100,000 colour or
    opacity codes off by more than 32 (docs/RATE_DISTORTION.md "Specks"; the benchmark's
    longer run: benchmarks/bench_codec.py --specks-only)."""
    from tests.support.real_capture import import_ladder, top_rung_specks, write_donut_sequence
    from viewer_py.format.recording import RecordingReader
    from viewer_py.interop import import_scenes

    files = write_donut_sequence(tmp_path / "frames", 4)
    s = import_ladder(files, tmp_path / "lad.t360", [24, 38])
    assert s["rungs"] == 2 and s["frames"] == 4
    with RecordingReader(tmp_path / "lad.t360") as r:
        assert [e["lsb_qp"] for e in r.header.extra["ladder"]] == [24, 38] and len(r) == 4
    import_scenes(files, tmp_path / "lossless.t360", qp=0)
    sp = top_rung_specks(tmp_path / "lad.t360", tmp_path / "lossless.t360")
    assert sp["gaussians"] > 150_000, sp  # (4 frames of the capture's ~46,000)
    assert sp["over_8"] > 0, f"no coding error at all: not a lossy rung? {sp}"
    assert sp["per_100k_over_32"] < 1.0, sp
