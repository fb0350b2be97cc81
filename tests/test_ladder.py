"""Bitrate ladders (docs/FORMAT.md 5.3): the ladder record format, the LadderEncoder (each
rung byte for byte a one-rung encoder's stream), half-resolution rungs (revision 1.3: their
own MSB, the downsampled maps), ladder recordings (the MSB once), the commands' --rungs /
--rung, and a ladder recording served by a real server."""
import json
import struct

import numpy as np
import pytest

from viewer_py.cli import EXIT_USAGE, main
from viewer_py.codec.encoder import Rung, StreamEncoder
from viewer_py.codec.sequence import encode_sequence
from viewer_py.codec.ladder import LadderEncoder
from viewer_py.codec.renditions import RenditionEncoder
from viewer_py.decode.frames import iter_recording
from viewer_py.format.downsample import downsample_maps
from viewer_py.format.ladder import LadderError, parse_rung_qps, parse_rungs, rung_header, rungs_of, single_rung_header
from viewer_py.format.quantize import Ranges
from viewer_py.format.recording import RecordingError, RecordingReader, RecordingWriter
from viewer_py.format.records import (
    ENVELOPE_SIZE, FRAME_FIXED, FRAME_FIXED_SIZE, KIND_LADDER, CorruptRecord, FrameRecord, LadderRecord,
    MalformedRecord, envelope, parse_record, split_ladder, verify_frame,
)
from viewer_py.synth.performer import SyntheticPerformer

QPS = [24, 32, 44]
FRAMES = 6
GOP = 3


def _ranges() -> Ranges:
    return Ranges(np.array([-1, 0, -1], np.float32), np.array([1, 2, 1], np.float32), -8.0, -2.0)


def _cams(views: int = 2) -> np.ndarray:
    cams = np.zeros((views, 9), np.float32)
    cams[:, 0] = 1.0
    cams[:, 7:] = 0.7
    return cams


def _ladder(lsbs=(b"lsb-zero", b"lsb-one!!", b"2"), msb=b"the-msb-au", key=True) -> LadderRecord:
    return LadderRecord(7, 12.5, key, _ranges(), _cams(), msb, list(lsbs))


def _raw_ladder(msb_len: int, lsb_lens: list[int], body: bytes, rungs: int | None = None) -> bytes:
    """A ladder record's bytes with the given declared lengths (valid CRC, maybe lying)."""
    fixed = FRAME_FIXED.pack(7, 1, 12.5, 2, 0, *_ranges().as_array().tolist())
    k = len(lsb_lens) if rungs is None else rungs
    lengths = struct.pack(f"<HHI{len(lsb_lens)}I", k, 0, msb_len, *lsb_lens)
    return envelope(KIND_LADDER, fixed + _cams().tobytes() + lengths + body)


# ---- format -----------------------------------------------------------------------------
def test_ladder_record_round_trip_and_split():
    lad = _ladder()
    data = lad.to_bytes()
    back, used = parse_record(data)
    assert used == len(data) and isinstance(back, LadderRecord)
    assert (back.frame_index, back.timestamp, back.keyframe, back.msb, back.lsbs) == (7, 12.5, True, lad.msb, lad.lsbs)
    assert np.array_equal(back.cameras, lad.cameras) and back.n_rungs == 3
    # each rung: exactly the frame record a one-rung stream of that LSB would hold
    rungs = split_ladder(data)
    assert rungs == tuple(lad.rung_record(r).to_bytes() for r in range(3))
    assert [parse_record(r)[0].lsb for r in rungs] == lad.lsbs
    # a frame record is its own only rung; verify_frame takes both kinds
    frame = lad.rung_record(1).to_bytes()
    assert split_ladder(frame) == (frame,)
    assert isinstance(verify_frame(data), LadderRecord) and isinstance(verify_frame(frame), FrameRecord)


def test_uplink_is_the_msb_once_plus_every_lsb_plus_a_small_fixed_part():
    lad = _ladder(lsbs=(b"a" * 5000, b"b" * 2000, b"c" * 700), msb=b"m" * 9000)
    views, k = lad.n_views, lad.n_rungs
    fixed = ENVELOPE_SIZE + FRAME_FIXED_SIZE + 36 * views + 8 + 4 * k  # 16 + 52 + 72 + 8 + 12 = 160
    assert len(lad.to_bytes()) == fixed + len(lad.msb) + sum(map(len, lad.lsbs)) == 16860
    # what K separate single-rung streams would send: the MSB and fixed part K times
    separate = sum(map(len, split_ladder(lad.to_bytes())))
    assert separate - len(lad.to_bytes()) == (k - 1) * (ENVELOPE_SIZE + FRAME_FIXED_SIZE + 36 * views + 8 + len(lad.msb)) - 4 * k


@pytest.mark.parametrize("make, why", [
    (lambda: _raw_ladder(3, [], b"msb", rungs=0), "0 rungs (1..8)"),
    (lambda: _raw_ladder(3, [1] * 9, b"msb" + b"x" * 9), "9 rungs (1..8)"),
    (lambda: _raw_ladder(3, [2, 2], b"msb" + b"xx" + b"yy", rungs=8), "payload too short for 8 rung lengths"),
    (lambda: _raw_ladder(3, [2, 5], b"msb" + b"xx" + b"yy"), "access-unit lengths 3 + [2, 5] do not match"),
    (lambda: _raw_ladder(3, [2, 2], b"msb" + b"xx" + b"yyEXTRA"), "do not match the payload"),
    (lambda: _raw_ladder(3, [2, 0], b"msb" + b"xx"), "an empty access unit"),
    (lambda: _raw_ladder(0, [2, 2], b"xx" + b"yy"), "an empty access unit (MSB 0"),
])
def test_malformed_ladder_records_are_refused_with_the_reason(make, why):
    data = make()
    with pytest.raises(MalformedRecord) as e:
        parse_record(data)
    assert why in str(e.value), str(e.value)
    with pytest.raises(MalformedRecord) as e2:
        split_ladder(data)
    assert why in str(e2.value)


def test_damaged_ladder_record_is_refused_by_split():
    data = bytearray(_ladder().to_bytes())
    data[-1] ^= 0xFF
    with pytest.raises(CorruptRecord):
        split_ladder(bytes(data))
    with pytest.raises(ValueError, match="1..8 rungs"):
        _ladder(lsbs=()).to_bytes()


def test_rung_qps_parse_and_refuse():
    assert parse_rung_qps("24, 32,44") == [24, 32, 44]
    for text, why in [("", "no rungs given"), ("24,abc", "'abc' is not an LSB QP"), ("32,24", "24 after 32"),
                      ("24,24", "24 after 24"), ("24,99", "outside 0..51"),
                      (",".join(map(str, range(10, 19))), "at most 8")]:
        with pytest.raises(ValueError) as e:
            parse_rung_qps(text)
        assert why in str(e.value), (text, str(e.value))


def test_half_resolution_rungs_carry_their_own_msb():
    """Revision 1.3: the last n_half rungs use the half MSB; a record of revision 1.2 (n_half
    0) is byte for byte what it was; the counts are checked."""
    lad = LadderRecord(7, 12.5, True, _ranges(), _cams(), b"full-msb", [b"l0", b"l1", b"h2"], b"half-msb", 1)
    data = lad.to_bytes()
    back, _ = parse_record(data)
    assert (back.msb, back.half_msb, back.n_half, back.lsbs) == (b"full-msb", b"half-msb", 1, [b"l0", b"l1", b"h2"])
    rungs = [parse_record(r)[0] for r in split_ladder(data, n_half=1)]
    assert [(r.msb, r.lsb) for r in rungs] == [(b"full-msb", b"l0"), (b"full-msb", b"l1"), (b"half-msb", b"h2")]
    assert _ladder().to_bytes() == _raw_ladder(10, [8, 9, 1], b"the-msb-au" + b"lsb-zero" + b"lsb-one!!" + b"2")
    with pytest.raises(MalformedRecord, match="carries 1 half-resolution rungs, the stream header's ladder declares 0"):
        split_ladder(data, n_half=0)
    with pytest.raises(ValueError, match="rung 0 is full resolution"):
        LadderRecord(7, 12.5, True, _ranges(), _cams(), b"m", [b"l0"], b"half", 1).to_bytes()
    bad = bytearray(data)  # n_half = 3 of 3 rungs
    struct.pack_into("<H", bad, ENVELOPE_SIZE + FRAME_FIXED_SIZE + 36 * 2 + 2, 3)
    with pytest.raises(MalformedRecord, match="3 half-resolution rungs of 3"):
        parse_record(envelope(KIND_LADDER, bytes(bad[ENVELOPE_SIZE:])))


def test_rungs_parse_half_resolution_rungs_last():
    assert parse_rungs("24,38, h30,h44") == [(24, 1), (38, 1), (30, 2), (44, 2)]
    for text, why in [("h30,24", "rung 0 is at full resolution"), ("24,h30,38", "after a half-resolution one"),
                      ("24,h30,h30", "h30 after 30"), ("24,hx", "'hx' is not an LSB QP")]:
        with pytest.raises(ValueError, match=why):
            parse_rungs(text)
    with pytest.raises(ValueError, match="half-resolution rungs"):
        parse_rung_qps("24,h30")
    h = rung_header(LadderEncoder(2, 64, 64, rungs=[24, (30, 2)]).header, 1)
    assert (h.tile_width, h.tile_height, h.extra["rung"]) == (32, 32, 1)
    from viewer_py.format.records import StreamHeader
    for ladder, why in [([{"lsb_qp": 24, "downsample": 2}], "rung 0 is at full resolution"),
                        ([{"lsb_qp": 24}, {"lsb_qp": 30, "downsample": 2}, {"lsb_qp": 44}], "after a half-resolution"),
                        ([{"lsb_qp": 24}, {"lsb_qp": 30, "downsample": 3}], "downsample must be 1 or 2")]:
        with pytest.raises(LadderError, match=why):
            rungs_of(StreamHeader(codec="hevc", views=1, tile_width=64, tile_height=64, fps=30.0,
                                  extra={"ladder": ladder}))


@pytest.mark.parametrize("codec", ["hevc", "vp9"])
def test_a_half_resolution_rung_decodes_the_downsampled_gaussians(codec, performer_frames, tmp_path):
    """The half rung's own stream: the maps downsampled (a quarter of the pixels, one
    Gaussian per 2x2 block holding any), quantized with the full rungs' ranges, keyframes at
    the same frames; its MSB (the mask and position high bytes) lossless; the full rungs stay
    byte for byte a one-rung encoder's."""
    p, frames = performer_frames
    path = tmp_path / "half.t360"
    header, _ = encode_sequence(iter(frames), path, rungs=[24, (38, 2)], codec=codec, gop=GOP, profile="tiny",
                                progress=False)
    single = StreamEncoder(p.views, p.width, p.height, p.fps, codec=codec, qp=24, gop=GOP, profile="tiny")
    assert [split_ladder(r.to_bytes(), n_half=1)[0] for r in RecordingReader(path)] == _encode(single, frames)
    got = list(iter_recording(path, rung=1))
    assert len(got) == FRAMES and got[0].header.tile_width == p.width // 2
    for f, maps, rec in zip(got, frames, RecordingReader(path)):
        half = downsample_maps(maps)
        want_view, want_y, want_x = np.nonzero(half.mask)
        np.testing.assert_array_equal(f.view, want_view)
        np.testing.assert_array_equal(f.pixel, want_y * half.width + want_x)
        assert f.record.keyframe == rec.keyframe and f.ranges.as_array().tolist() == rec.ranges.as_array().tolist()
        assert 0.15 * maps.n_valid < len(f.view) < 0.4 * maps.n_valid
    s = json.loads(json.dumps(__import__("viewer_py.commands.format_cmds", fromlist=["x"]).recording_summary(path)))
    assert s["ladder"][1]["downsample"] == 2 and s["ladder"][1]["mbit_per_s"] < s["ladder"][0]["mbit_per_s"]


def test_downsampling_keeps_the_most_opaque_gaussian_of_each_block_grown_to_cover_it(performer_frames):
    _, frames = performer_frames
    maps = frames[0]
    half = downsample_maps(maps)
    assert half.mask.shape == (maps.n_views, maps.height // 2, maps.width // 2)
    v, y, x = np.argwhere(half.mask)[0]
    block = (v, slice(2 * y, 2 * y + 2), slice(2 * x, 2 * x + 2))
    opac = np.where(maps.mask[block], maps.opacities[block], -1)
    by, bx = np.unravel_index(np.argmax(opac), (2, 2))
    np.testing.assert_array_equal(half.positions[v, y, x], maps.positions[v, 2 * y + by, 2 * x + bx])
    np.testing.assert_allclose(half.scales[v, y, x], 2 * maps.scales[v, 2 * y + by, 2 * x + bx], rtol=1e-6)
    assert half.mask.sum() == maps.mask.reshape(maps.n_views, maps.height // 2, 2, maps.width // 2, 2).any((2, 4)).sum()


# ---- encoder ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def performer_frames():
    perf = SyntheticPerformer("tiny")
    return perf.profile, [perf.frame(i) for i in range(FRAMES)]


def _encode(enc, frames) -> list[bytes]:
    return [r for m in frames for r in enc.encode(m)] + enc.flush()


@pytest.mark.parametrize("codec", ["hevc", "vp9"])
def test_every_rung_is_byte_for_byte_a_single_rung_encoders_stream(codec, performer_frames):
    p, frames = performer_frames
    lad = LadderEncoder(p.views, p.width, p.height, p.fps, codec=codec, rungs=QPS, gop=GOP, profile="tiny")
    ladder = _encode(lad, frames)
    assert len(ladder) == FRAMES and all(parse_record(r)[0].n_rungs == 3 for r in ladder)
    assert lad.header.extra["ladder"] == [{"lsb_qp": q} for q in QPS] and lad.header.lsb_qp == QPS[0]
    for r, qp in enumerate(QPS):
        single = StreamEncoder(p.views, p.width, p.height, p.fps, codec=codec, qp=qp, gop=GOP, profile="tiny")
        assert [split_ladder(rec)[r] for rec in ladder] == _encode(single, frames), f"{codec} rung {r} (QP {qp})"
        # the rung's header is the single-rung encoder's but for extra.ladder / extra.rung
        h = rung_header(lad.header, r)
        assert h.lsb_qp == qp and h.extra["rung"] == r
        assert single_rung_header(lad.header, r).to_json() == single.header.to_json()


def test_bitrate_rungs_spend_what_their_targets_say(performer_frames):
    """Bitrate rungs: each LSB stream re-budgeted at keyframes from the shared MSB rate
    (x265's average-bitrate mode is not deterministic run to run, so no byte comparison)."""
    p, frames = performer_frames
    rungs = [Rung(bitrate=2_000_000), Rung(bitrate=800_000)]
    lad = LadderEncoder(p.views, p.width, p.height, p.fps, rungs=rungs, gop=GOP, profile="tiny")
    recs = [parse_record(r)[0] for r in _encode(lad, frames)]
    assert lad.header.extra["ladder"] == [{"lsb_qp": 24, "bitrate": 2_000_000}, {"lsb_qp": 24, "bitrate": 800_000}]
    assert "bitrate" not in lad.header.extra and single_rung_header(lad.header, 1).extra["bitrate"] == 800_000
    lsb = [sum(len(r.lsbs[i]) for r in recs) for i in range(2)]
    assert lsb[0] > 1.3 * lsb[1] > 0, lsb


def test_ladder_encoder_refuses_bad_rungs():
    with pytest.raises(ValueError, match=r"\(increasing LSB QP\), got QP 32 then 24"):
        LadderEncoder(2, 64, 64, rungs=[32, 24])
    with pytest.raises(ValueError, match="1..8 rungs"):
        LadderEncoder(2, 64, 64, rungs=[])
    with pytest.raises(ValueError, match="decreasing bitrates"):
        LadderEncoder(2, 64, 64, rungs=[Rung(bitrate=1_000_000), Rung(bitrate=2_000_000)])
    with pytest.raises(TypeError, match="rungs="):
        LadderEncoder(2, 64, 64, rungs=[24], qp=30)


def test_renditions_each_carry_their_own_ladder(performer_frames):
    p, frames = performer_frames
    enc = RenditionEncoder(p.views, p.width, p.height, p.fps, codecs=["hevc", "vp9"], rungs=QPS, gop=GOP,
                           profile="tiny")
    out = {c: [] for c in enc.codecs}
    for m in frames:
        for c, recs in enc.encode(m).items():
            out[c] += recs
    for c, recs in enc.flush().items():
        out[c] += recs
    for c in ("hevc", "vp9"):
        h = enc.headers[c]
        assert h.codec == c and h.extra["renditions"] == ["hevc", "vp9"] and len(rungs_of(h)) == 3
        assert len(out[c]) == FRAMES and all(parse_record(r)[0].n_rungs == 3 for r in out[c])
    # the same frames, keyframes and ranges in both codecs (checked by the encoder, seen here)
    assert [split_ladder(r)[0][16:68] for r in out["hevc"]] == [split_ladder(r)[0][16:68] for r in out["vp9"]]


# ---- recordings -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recordings(tmp_path_factory, performer_frames):
    """A 3-rung ladder recording and the three single-rung recordings of its QPs."""
    _, frames = performer_frames
    d = tmp_path_factory.mktemp("ladder_rec")
    kw = dict(codec="hevc", gop=GOP, profile="tiny", progress=False)
    ladder, _ = encode_sequence(iter(frames), d / "ladder.t360", rungs=QPS, **kw)
    for qp in QPS:
        encode_sequence(iter(frames), d / f"qp{qp}.t360", qp=qp, **kw)
    return d


def test_ladder_recording_holds_the_msb_once(recordings):
    lad = recordings / "ladder.t360"
    singles = [recordings / f"qp{q}.t360" for q in QPS]
    with RecordingReader(lad) as r:
        assert len(r) == FRAMES and r.report.clean and list(r.frame_indices) == list(range(FRAMES))
        assert list(r.keyframe_positions) == [0, 3]
        recs = [r[i] for i in range(len(r))]
        raws = [r.raw_at(i) for i in range(len(r))]
        header_len = len(r.header_bytes())
    assert all(isinstance(x, LadderRecord) for x in recs)
    # the file is its header and its ladder records, nothing else
    assert lad.stat().st_size == header_len + sum(map(len, raws))
    msb = sum(len(x.msb) for x in recs)
    total_singles = sum(p.stat().st_size for p in singles)
    assert lad.stat().st_size < total_singles - 2 * msb  # three single-rung files hold the MSB three times
    for rung, path in enumerate(singles):
        with RecordingReader(path) as s:
            assert [split_ladder(x)[rung] for x in raws] == [s.raw_at(i) for i in range(len(s))]


def test_ladder_recording_plays_rung_0_by_default_and_any_rung_on_request(recordings):
    def codes(path, **kw):
        return [(f.frame_index, f.codes.color.tobytes(), f.codes.position.tobytes()) for f in iter_recording(path, **kw)]

    lad = recordings / "ladder.t360"
    assert codes(lad) == codes(recordings / "qp24.t360")
    assert codes(lad, rung=2) == codes(recordings / "qp44.t360")
    assert codes(lad, rung=2) != codes(lad)
    # from a frame in the middle: decoding starts at the keyframe before it, in that rung
    assert codes(lad, start_frame=4, stop_frame=5, rung=1) == codes(recordings / "qp32.t360", start_frame=4, stop_frame=5)
    with pytest.raises(RecordingError, match="rung 3 does not exist: the stream has rungs 0..2"):
        next(iter_recording(lad, rung=3))
    # an old (single-rung) recording plays as before; it has rung 0 only
    with pytest.raises(RecordingError, match="rung 1 does not exist: the stream has rungs 0..0"):
        next(iter_recording(recordings / "qp24.t360", rung=1))


def test_writer_keeps_ladder_recordings_consistent(recordings, tmp_path):
    with RecordingReader(recordings / "ladder.t360") as r:
        header, raw = r.header, r.raw_at(0)
    with RecordingReader(recordings / "qp24.t360") as r:
        plain_header, plain = r.header, r.raw_at(0)
    with RecordingWriter(tmp_path / "a.t360", header) as w:
        with pytest.raises(RecordingError, match="carries a frame record, the stream header's ladder has 3 rungs"):
            w.append(plain)
        two = parse_record(raw)[0]
        two.lsbs = two.lsbs[:2]
        with pytest.raises(RecordingError, match="carries 2 rungs, the stream header's ladder has 3 rungs"):
            w.append(two)
        w.append(raw)
    with RecordingWriter(tmp_path / "b.t360", plain_header) as w:
        with pytest.raises(RecordingError, match="is a ladder record but the stream header declares no extra.ladder"):
            w.append(raw)
    # reopened for appending: the index (rebuilt from the file) holds the ladder record
    with RecordingWriter(tmp_path / "a.t360") as w:
        assert len(w) == 1
        w.append(parse_record(raw)[0])
    with RecordingReader(tmp_path / "a.t360") as r:
        assert len(r) == 2 and r.raw_at(1) == raw


# ---- commands ---------------------------------------------------------------------------
def _cli(capsys, *args) -> tuple[int, str, str]:
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_encode_rungs_and_inspect(tmp_path, capsys):
    out = tmp_path / "l.t360"
    code, text, _ = _cli(capsys, "encode", "synth:tiny:4", "-o", str(out), "--rungs", "24,36", "--gop", "2",
                         "--no-progress")
    assert code == 0 and "ladder of 2 rungs at LSB QP 24,36" in text
    code, text, _ = _cli(capsys, "inspect", str(out), "--json")
    s = json.loads(text)
    assert code == 0 and [g["lsb_qp"] for g in s["ladder"]] == [24, 36]
    with RecordingReader(out) as r:
        recs = list(r)
    msb = sum(len(x.msb) for x in recs)
    assert s["bytes"]["msb"] == msb
    assert [g["lsb_bytes"] for g in s["ladder"]] == [sum(len(x.lsbs[i]) for x in recs) for i in range(2)]
    assert s["ladder"][0]["lsb_bytes"] > s["ladder"][1]["lsb_bytes"] > 0
    code, text, _ = _cli(capsys, "inspect", str(out))
    assert code == 0 and "rung 1 (LSB QP 36): LSB" in text and "(once, shared by every rung)" in text


@pytest.mark.parametrize("args, why", [
    (["--rungs", "24,abc"], "'abc' is not an LSB QP"),
    (["--rungs", "32,24"], "QPs must increase: 24 after 32"),
    (["--rungs", "24,60"], "outside 0..51"),
    (["--rungs", "24,32", "--qp", "20"], "leave out --qp"),
    (["--rungs", "24,32", "--bitrate", "5M"], "leave out --bitrate"),
])
def test_encode_rungs_errors(tmp_path, capsys, args, why):
    try:
        code, _, err = _cli(capsys, "encode", "synth:tiny:2", "-o", str(tmp_path / "x.t360"), "--no-progress", *args)
    except SystemExit as e:  # argparse: the --rungs value itself
        code, err = e.code, capsys.readouterr().err
    assert code == EXIT_USAGE and why in err, err
    assert not (tmp_path / "x.t360").exists()


def test_rung_option_errors(recordings, tmp_path, capsys):
    lad = str(recordings / "ladder.t360")
    code, _, err = _cli(capsys, "decode", lad, "-o", str(tmp_path / "d"), "--rung", "3", "--no-progress")
    assert code == EXIT_USAGE and "rung 3 does not exist: the stream has rungs 0..2" in err
    # (a live stream's --rung is ?rung=N: tests/test_live_viewer.py)
    with pytest.raises(SystemExit) as e:
        main(["snapshot", lad, "--rung", "-1", "-o", str(tmp_path / "s.png")])
    assert e.value.code == EXIT_USAGE and "expected 0 (the best) or a higher rung number" in capsys.readouterr().err


def test_export_mp4_of_a_rung_is_the_export_of_that_rungs_own_stream(recordings, tmp_path, capsys):
    code, _, _ = _cli(capsys, "export-mp4", str(recordings / "ladder.t360"), "--rung", "2", "-o", str(tmp_path / "r2"))
    assert code == 0
    code, _, _ = _cli(capsys, "export-mp4", str(recordings / "qp44.t360"), "-o", str(tmp_path / "qp44"))
    assert code == 0
    for name in ("msb.mp4", "lsb.mp4", "frames.jsonl"):
        assert (tmp_path / "r2" / name).read_bytes() == (tmp_path / "qp44" / name).read_bytes(), name


# ---- served -----------------------------------------------------------------------------
def test_server_plays_a_ladder_recording_as_rung_0_frame_records(recordings, tmp_path):
    """The recording player publishes ladder records as they are stored; a viewer pinned to
    rung 0 gets rung 0's header (extra.rung 0) and rung 0's exact frame records. (An unpinned
    viewer starts at the lowest rung and climbs: tests/test_adaptation.py.)"""
    import shutil

    from tests.support.servers import ServerThread, make_config, open_viewer, recv_n

    path = tmp_path / "lad.t360"
    shutil.copy(recordings / "ladder.t360", path)
    with RecordingReader(path) as r:
        want = [split_ladder(r.raw_at(i))[0] for i in range(len(r))]
    srv = ServerThread(make_config(tmp_path, recordings=[path], loop_recordings=False)).start()
    try:
        ws = open_viewer(f"{srv.ws}/ws/lad?rung=0")
        try:
            msgs = recv_n(ws, 1 + FRAMES, timeout=20)
        finally:
            ws.close()
    finally:
        srv.stop()
    header = parse_record(msgs[0])[0]
    assert header.extra["rung"] == 0 and header.extra["ladder"] == [{"lsb_qp": q} for q in QPS]
    # (the player re-stamps capture times: compare everything but the timestamp)
    got = [parse_record(m)[0] for m in msgs[1:]]
    exp = [parse_record(m)[0] for m in want]
    assert all(isinstance(g, FrameRecord) for g in got)
    assert [(g.frame_index, g.keyframe, g.msb, g.lsb) for g in got] == [(e.frame_index, e.keyframe, e.msb, e.lsb) for e in exp]


# ---- the demo ---------------------------------------------------------------------------
def test_demo_is_a_three_rung_ladder_and_its_cache_key_names_the_rungs(tmp_path):
    from server.config import ServerConfig
    from server.sources.demo import demo_cache_key, ensure_demo_recording

    cfg = ServerConfig(demo_profile="tiny", demo_frames=4, demo_gop=2, demo_codec="hevc", progress=False,
                       data_dir=tmp_path).validate()
    assert cfg.demo_ladder == [24, 32, 44]
    path, info = ensure_demo_recording(cfg)
    assert info["cache"] == "miss" and info["rungs"] == [24, 32, 44] and "-qp24-32-44-" in path.name
    with RecordingReader(path) as r:
        assert rungs_of(r.header) == [{"lsb_qp": q} for q in QPS] and len(r) == 4
        assert all(isinstance(x, LadderRecord) and x.n_rungs == 3 for x in r)
    assert ensure_demo_recording(cfg)[1]["cache"] == "hit"
    one = ServerConfig(demo_profile="tiny", demo_frames=4, demo_gop=2, demo_codec="hevc", demo_rungs=[],
                       data_dir=tmp_path).validate()
    assert one.demo_ladder == [24] and demo_cache_key(one)[0] != demo_cache_key(cfg)[0]
    assert "-qp24-v" in demo_cache_key(one)[0] and "rungs" not in demo_cache_key(one)[1]
    other = ServerConfig(demo_profile="tiny", demo_frames=4, demo_gop=2, demo_codec="hevc", demo_rungs=[24, 36],
                         data_dir=tmp_path).validate()
    assert demo_cache_key(other)[1]["rungs"] == [24, 36] and demo_cache_key(other)[0] != demo_cache_key(cfg)[0]


def test_demo_rungs_settings(tmp_path):
    from server.config import ConfigError, ServerConfig

    def cfg(**kw):
        return ServerConfig(data_dir=tmp_path, **kw).validate()

    assert cfg(demo_qp=28).demo_ladder == [28, 36, 48]
    assert cfg(demo_qp=40).demo_ladder == [40, 48]  # (60 is past the encoder's 51)
    assert ServerConfig.from_env({"TELE360_DEMO_RUNGS": "20,30"}, data_dir=tmp_path).validate().demo_ladder == [20, 30]
    assert ServerConfig.from_env({"TELE360_DEMO_RUNGS": ""}, data_dir=tmp_path).validate().demo_ladder == [24]
    for kw, why in [(dict(demo_rungs="30,20"), "demo rungs: rungs go best first"),
                    (dict(demo_rungs=[24, 70]), "demo rungs: rung QP 70 is outside 0..51"),
                    (dict(demo_qp=30, demo_rungs=[24, 32]), "demo QP 30 and demo rungs 24,32 disagree")]:
        with pytest.raises(ConfigError) as e:
            cfg(**kw)
        assert why in str(e.value), str(e.value)


def test_first_demo_start_serves_the_best_rung_then_the_ladder(tmp_path, caplog):
    """Without the ladder in the cache the demo goes live with its best rung alone (a
    one-rung encode: no slower than before ladders), encodes the ladder behind it and then
    serves the ladder; the next start finds the ladder in the cache."""
    import logging

    from server.sources.demo import _cache_files, demo_cache_key, top_rung_config
    from tests.support.servers import ServerThread, make_config, open_viewer, recv_n
    from tests.support.waiting import wait_for

    def demo_config():
        return make_config(tmp_path, demo=True, demo_profile="tiny", demo_frames=6, demo_gop=3, demo_codec="hevc")

    cfg = demo_config()
    caplog.set_level(logging.INFO, logger="tele360.server")
    srv = ServerThread(cfg).start()
    try:
        source = srv.app.state.server.sources["demo"]
        wait_for(lambda: source.info.get("ladder") == "ready", timeout=60, what="the demo's ladder")
        v = open_viewer(f"{srv.ws}/ws/demo?rung=0")
        header = parse_record(recv_n(v, 1, timeout=10)[0])[0]
        v.close()
        startup = srv.get("/api/streams/demo")[1]["startup"]
    finally:
        srv.stop()
    ready = [r for r in caplog.records if r.getMessage() == "demo source ready"]
    assert [r.kv["rungs"] for r in ready] == ["24"]  # went live with the best rung alone
    assert header.extra["ladder"] == [{"lsb_qp": q} for q in QPS] and header.extra["rung"] == 0
    assert startup["rungs"] == QPS and startup["cache"] == "miss" and startup["ladder_s"] >= startup["ready_s"]
    # the ladder is cached, the best-rung-alone entry is gone (it is the ladder's rung 0)
    assert all(f.is_file() for f in _cache_files(cfg))
    assert not any(f.exists() for f in _cache_files(top_rung_config(cfg)))
    assert demo_cache_key(cfg)[0] != demo_cache_key(top_rung_config(cfg))[0]
    srv = ServerThread(demo_config()).start()
    try:
        wait_for(lambda: srv.app.state.server.sources["demo"].state == "ready", timeout=20, what="the demo")
        startup = srv.get("/api/streams/demo")[1]["startup"]
        assert startup["cache"] == "hit" and startup["rungs"] == QPS and "ladder" not in startup
        assert "ladder" in srv.app.state.server.hub.get("demo").header.extra
    finally:
        srv.stop()


def test_producer_sends_ladder_records_and_the_server_keeps_every_rung(recordings, tmp_path):
    """The producer SDK sends a ladder recording as it is stored: the uplink is the MSB once
    plus every rung's LSB, and the server's stream carries all three rungs."""
    import asyncio

    from tests.support.servers import ServerThread, TOKEN, make_config
    from tests.support.waiting import wait_for
    from viewer_py.transport.producer import Producer

    with RecordingReader(recordings / "ladder.t360") as r:
        header, raws = r.header, [r.raw_at(i) for i in range(len(r))]
    srv = ServerThread(make_config(tmp_path)).start()

    async def push() -> Producer:
        async with Producer(f"{srv.ws}/ingest/lad", TOKEN) as p:
            await p.send_header(header)
            await p.send_record(parse_record(raws[0])[0])  # a LadderRecord object
            for raw in raws[1:]:
                await p.send_record(raw)  # or its bytes
        return p

    try:
        p = asyncio.run(push())
        assert p.bytes_sent == len(header.to_bytes()) + sum(map(len, raws))
        hub = srv.app.state.server.hub
        wait_for(lambda: hub.get("lad") is not None and hub.get("lad").frames_in == FRAMES, timeout=10,
                 what="every frame")
        assert p.errors == [] and hub.get("lad").n_rungs == 3
    finally:
        srv.stop()
