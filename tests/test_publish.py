"""``tele360 publish`` (docs/PUBLISH.md): the folder it writes (recordings, indexes,
manifest.json, poster.png, the player, index.html), the manifest's fields against the
recording's own records, the segments layout, ladders (one recording per rung) and the
inputs it refuses. The browser side: tests/test_publish_browser.py."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.support.published import encode_take, gop_of, publish, stream_of
from viewer_py.cli import main as tele360_main
from viewer_py.format.manifest import MANIFEST_VERSION, ManifestError, check_manifest
from viewer_py.format.recording import RecordingReader
from viewer_py.format.records import KIND_AUDIO, KIND_FRAME, AudioRecord, iter_records, parse_record

FRAMES, GOP = 12, 4


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    return encode_take(tmp_path_factory.mktemp("publish") / "take.t360", frames=FRAMES, gop=GOP)


@pytest.fixture(scope="module")
def published(take, tmp_path_factory):
    out = tmp_path_factory.mktemp("published") / "site"
    return out, publish(take, out, "--poster-frame", "5", "--camera", "view:1")


def test_folder_holds_everything_a_static_host_needs(published):
    out, m = published
    for name in ["index.html", "manifest.json", "poster.png", "take.t360", "take.t360.idx", "take.vp9.t360",
                 "take.vp9.t360.idx", "player/web/player.js", "player/web/transport/static_recording.js",
                 "player/shaders/wgsl/render.wgsl", "player/shaders/wgsl/chunks/workgroup_scan.wgsl"]:
        assert (out / name).is_file(), name
    page = (out / "index.html").read_text()
    assert '<tele360-player src="manifest.json"' in page and 'src="player/web/player.js"' in page
    assert 'camera="view:1"' in page
    from PIL import Image

    with Image.open(out / "poster.png") as im:
        assert im.size == (m["poster"]["width"], m["poster"]["height"]) == (512, 512)
        assert np.asarray(im.convert("RGB")).max() > 0  # the performer, not a blank picture
    assert m["poster"] == {"url": "poster.png", "frame": 5, "camera": "view:1", "width": 512, "height": 512}


def test_manifest_describes_the_recordings_byte_for_byte(published):
    out, m = published
    assert check_manifest(m) is m
    assert (m["format"], m["manifest_version"], m["layout"]) == ("tele360-manifest", MANIFEST_VERSION, "ranges")
    assert (m["frames"], m["first_frame"], m["last_frame"], m["fps"], m["gop"]) == (FRAMES, 0, FRAMES - 1, 15.0, GOP)
    assert (m["views"], m["tile_width"], m["tile_height"], m["codecs"], m["rungs"]) == (2, 64, 64, ["hevc", "vp9"], 1)
    assert m["duration_s"] == pytest.approx(FRAMES / 15.0)
    for s in m["streams"]:
        data = (out / s["url"]).read_bytes()
        assert s["bytes"] == len(data)
        header, n = parse_record(data)
        assert n == s["header"]["length"] and header.codec == s["codec"] and s["codec_strings"] == header.codec_strings
        assert s["bitrate_bps"] == round((len(data) - n) * 8 / (FRAMES / 15.0))
        with RecordingReader(out / s["url"]) as r:
            keys = [int(r.frame_indices[k]) for k in r.keyframe_positions]
        assert [row["frame"] for row in s["keyframes"]] == keys == list(range(0, FRAMES, GOP))
        for row in s["keyframes"]:  # each row's bytes are exactly its GOP's frame records
            recs = list(iter_records(data[row["offset"]:row["offset"] + row["length"]]))
            assert [r.frame_index for r in recs] == list(range(row["frame"], row["last_frame"] + 1))
            assert len(recs) == row["frames"] and recs[0].keyframe and not any(r.keyframe for r in recs[1:])
    assert stream_of(m, "vp9")["url"] == "take.vp9.t360"
    assert gop_of(stream_of(m, "vp9"), 6)["frame"] == 4


def test_segments_layout_holds_the_same_bytes_as_the_ranges(take, published, tmp_path):
    out, ranged = published
    m = publish(take, tmp_path / "seg", "--layout", "segments")
    assert m["layout"] == "segments"
    for s, r in zip(m["streams"], ranged["streams"]):
        data = (tmp_path / "seg" / s["url"]).read_bytes()
        assert data == (out / r["url"]).read_bytes()  # the recording is there too
        h = s["header"]
        assert (tmp_path / "seg" / h["url"]).read_bytes() == data[:h["length"]]
        for row in s["keyframes"]:
            seg = (tmp_path / "seg" / row["url"]).read_bytes()
            assert seg == data[row["offset"]:row["offset"] + row["length"]], row["url"]


def test_ladder_recording_publishes_one_frame_record_recording_per_rung(tmp_path):
    from tests.support.servers import write_ladder_recording

    rec = write_ladder_recording(tmp_path / "lad.t360", frames=8, gop=4, qps=(24, 40))
    m = publish(rec, tmp_path / "site")
    assert m["rungs"] == 2 and [s["rung"] for s in m["streams"]] == [0, 1]
    assert [s["url"] for s in m["streams"]] == ["lad.rung0.t360", "lad.rung1.t360"]
    assert (tmp_path / "site" / "lad.t360").is_file()  # the ladder recording itself, for the tools
    sizes = []
    for s in m["streams"]:
        data = (tmp_path / "site" / s["url"]).read_bytes()
        kinds = {data[o + 4] for o in (row["offset"] for row in s["keyframes"])}
        assert kinds == {KIND_FRAME}  # the browser never sees ladder records
        header, _ = parse_record(data)
        assert "ladder" not in header.extra
        sizes.append(len(data))
    assert sizes[1] < sizes[0]  # rung 1 is the cheaper one


def test_bad_inputs_are_refused_with_a_reason(take, tmp_path, capsys):
    def run(*args):
        rc = tele360_main(["publish", *args])
        return rc, capsys.readouterr().err

    rc, err = run(str(tmp_path / "missing.t360"), "-o", str(tmp_path / "a"))
    assert rc == 3 and "no such recording file" in err
    junk = tmp_path / "junk.t360"
    junk.write_bytes(b"not a recording at all")
    rc, err = run(str(junk), "-o", str(tmp_path / "b"))
    assert rc == 1 and "not a tele360 recording" in err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    rc, err = run(str(take), "-o", str(tmp_path / "full"))
    assert rc == 3 and "not empty" in err and "--force" in err
    rc, err = run(str(take), "-o", str(tmp_path / "c"), "--poster-frame", "99")
    assert rc == 2 and "--poster-frame 99" in err and "0..11" in err
    rc, err = run(str(take), "-o", str(tmp_path / "d"), "--camera", "sideways")
    assert rc == 2 and "view:" in err
    # a rendition listed by the header but missing beside the primary
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(take, lone / "take.t360")
    rc, err = run(str(lone / "take.t360"), "-o", str(tmp_path / "e"))
    assert rc == 1 and "rendition vp9 is missing" in err
    # a damaged record in the middle: a player would stop there
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("take.t360", "take.vp9.t360"):
        shutil.copy(take.with_name(name), bad / name)
    with RecordingReader(bad / "take.vp9.t360") as r:
        off = int(r.index[6]["offset"]) + 100
    raw = bytearray((bad / "take.vp9.t360").read_bytes())
    raw[off] ^= 0xFF
    (bad / "take.vp9.t360").write_bytes(bytes(raw))
    rc, err = run(str(bad / "take.t360"), "-o", str(tmp_path / "f"))
    assert rc == 1 and "damaged" in err and "take.vp9.t360" in err


def test_check_manifest_names_what_is_wrong(published):
    _, m = published
    with pytest.raises(ManifestError, match="not a tele360 manifest"):
        check_manifest({"frames": 1})
    with pytest.raises(ManifestError, match="manifest version 2"):
        check_manifest({**m, "manifest_version": 2})
    with pytest.raises(ManifestError, match="no 'fps'"):
        check_manifest({k: v for k, v in m.items() if k != "fps"})
    broken = json.loads(json.dumps(m))
    broken["streams"][1]["keyframes"][1]["offset"] += 1
    with pytest.raises(ManifestError, match="do not tile"):
        check_manifest(broken)
    short = json.loads(json.dumps(m))
    short["frames"] = FRAMES + 1
    with pytest.raises(ManifestError, match="covers 12 frames"):
        check_manifest(short)


def test_a_recording_with_sound_publishes_its_sound_with_its_frames(tmp_path):
    """The audio records (docs/AUDIO.md) go into every published stream, each GOP's bytes
    holding the sound of its frames (the records before each frame, and after the last):
    the rows still tile the file, the packets are the source's, byte for byte."""
    rec = encode_take(tmp_path / "snd.t360", frames=FRAMES, gop=GOP, sound=True)
    m = publish(rec, tmp_path / "site")
    with RecordingReader(rec) as r:
        want = [a.to_bytes() for a in r.iter_audio()]
    assert len(want) >= FRAMES / 15.0 / 0.02 - 1  # (20 ms packets over the frames' 0.8 s)
    for s in m["streams"]:
        assert s["audio"] and s["audio"]["codec"] == "opus" and s["audio"]["sample_rate"] == 48000
        data = (tmp_path / "site" / s["url"]).read_bytes()
        sound, frames = [], []
        for row in s["keyframes"]:
            recs = list(iter_records(data[row["offset"]:row["offset"] + row["length"]]))
            kinds = [KIND_AUDIO if isinstance(x, AudioRecord) else KIND_FRAME for x in recs]
            frames += [x.frame_index for x, k in zip(recs, kinds) if k == KIND_FRAME]
            sound += [x.to_bytes() for x, k in zip(recs, kinds) if k == KIND_AUDIO]
            first = next(x for x, k in zip(recs, kinds) if k == KIND_FRAME)
            assert first.keyframe and first.frame_index == row["frame"]
        assert frames == list(range(FRAMES)) and sound == want, s["url"]
    # without sound the entry says so
    assert all(s["audio"] is None for s in publish(encode_take(tmp_path / "quiet.t360", frames=4, gop=4),
                                                   tmp_path / "quiet")["streams"])
