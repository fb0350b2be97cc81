"""The Python decoder still reproduces the committed golden vectors exactly."""
from pathlib import Path

import numpy as np
import pytest

from viewer_py.codec.decoder import StreamDecoder
from viewer_py.decode.reassemble import reassemble
from viewer_py.format.recording import RecordingReader

GOLDEN = Path(__file__).resolve().parent / "golden"


@pytest.mark.parametrize("codec", ["hevc", "vp9", "av1"])
def test_python_decoding_matches_golden(codec):
    exp = np.load(GOLDEN / f"tiny_{codec}_expected.npz")
    with RecordingReader(GOLDEN / f"tiny_{codec}.t360") as r:
        assert r.header.codec == codec and r.header.views == 2 and len(r) == 4
        dec = StreamDecoder(r.header)
        planes = [p for rec in r for p in dec.decode(rec)] + dec.flush()
        header = r.header
    assert len(planes) == 4
    for i, pl in enumerate(planes):
        fr = reassemble(pl, header)
        g = fr.gaussians()
        assert fr.frame_index == int(exp[f"f{i}_frame_index"])
        assert np.array_equal(pl.msb, exp[f"f{i}_msb"]) and np.array_equal(pl.lsb, exp[f"f{i}_lsb"])
        for name, got in [("position", fr.codes.position), ("scale", fr.codes.scale), ("rotation", fr.codes.rotation),
                          ("color", fr.codes.color), ("opacity", fr.codes.opacity), ("view", fr.view), ("pixel", fr.pixel),
                          ("positions", g.positions), ("scales", g.scales), ("rotations", g.rotations),
                          ("colors", g.colors), ("opacities", g.opacities)]:
            want = exp[f"f{i}_{name}"]
            assert got.dtype == want.dtype and np.array_equal(got, want), f"frame {i} {name}"
        assert len(fr) > 500  # a real performer, not an empty frame


@pytest.mark.parametrize("codec", ["hevc", "vp9", "av1"])
def test_live_decoding_has_no_frame_delay(codec):
    """A live viewer gets each frame's planes from that frame's record, not later."""
    with RecordingReader(GOLDEN / f"tiny_{codec}.t360") as r:
        dec = StreamDecoder(r.header, threads="slice")
        for rec in r:
            assert len(dec.decode(rec)) == 1
