"""Padding of empty LSB pixels (viewer_py/format/padding.py): it changes only bytes the mask
marks empty, leaves the MSB canvas (and so the mask) alone, and really is smooth."""
import numpy as np
import pytest

from tests.maps_factory import smooth_maps
from viewer_py.codec.decoder import StreamDecoder
from viewer_py.codec.encoder import StreamEncoder
from viewer_py.decode.reassemble import reassemble
from viewer_py.format.canvas import LSB_ROWS, pack
from viewer_py.format.padding import pad_lsb
from viewer_py.format.quantize import compute_ranges, quantize
from viewer_py.format.records import parse_record
from viewer_py.synth.performer import SyntheticPerformer


def packed(maps):
    m = maps.mask
    pos, scales = maps.positions[m], maps.scales[m]
    ranges = compute_ranges(pos, np.log(scales.astype(np.float64)))
    codes = quantize(pos, scales, maps.rotations[m], maps.colors[m], maps.opacities[m], ranges)
    return pack(codes, m, True)


def canvas_mask(mask, rows):
    """(N,H,W) mask -> (rows*H, N*W) canvas mask, the same for every tile row."""
    n, h, w = mask.shape
    return np.tile(mask.transpose(1, 0, 2).reshape(h, n * w), (rows, 1))


@pytest.mark.parametrize("shape", [(2, 64, 64), (3, 30, 46), (1, 17, 9)])
def test_padding_changes_only_empty_pixels_and_fills_them_all(shape):
    n, h, w = shape
    maps = smooth_maps(n=n, h=h, w=w, coverage=0.3)
    _, lsb = packed(maps)
    out = pad_lsb(lsb, maps.mask)
    valid = canvas_mask(maps.mask, LSB_ROWS)
    assert out.shape == lsb.shape and out.dtype == np.uint8
    assert np.array_equal(out[valid], lsb[valid]), "valid pixels keep their exact bytes"
    assert (out[~valid][:, :2] != 0).any(), "empty pixels are filled, not left 0"
    assert (out[4 * h:, :, 2] == 0).all(), "the padding channel stays 0"
    assert np.array_equal(lsb, packed(maps)[1]), "the input is not modified"


def test_padding_is_smooth_the_fill_stays_within_the_valid_range():
    maps = smooth_maps(n=2, coverage=0.4)
    _, lsb = packed(maps)
    out = pad_lsb(lsb, maps.mask).astype(int)
    valid = canvas_mask(maps.mask, LSB_ROWS)
    for c in range(3):
        for r in range(LSB_ROWS):
            tile = slice(r * 64, (r + 1) * 64)
            v = lsb[tile, :, c][valid[tile]]
            fill = out[tile, :, c][~valid[tile]]
            assert fill.min() >= v.min() and fill.max() <= v.max(), "averages of valid values, never beyond them"
    # the jumps across the silhouettes (neighbours of which one is valid, one empty) shrink
    def edge_jumps(a):
        a = a.astype(int)
        dx = np.abs(np.diff(a, axis=1))[valid[:, :-1] != valid[:, 1:]]
        dy = np.abs(np.diff(a, axis=0))[valid[:-1] != valid[1:]]
        return dx.sum() + dy.sum()
    assert edge_jumps(out) < 0.2 * edge_jumps(lsb)

def test_views_without_gaussians_and_full_masks_are_left_alone():
    maps = smooth_maps(n=2)
    maps.mask[1] = False
    _, lsb = packed(maps)
    out = pad_lsb(lsb, maps.mask)
    assert (out.reshape(LSB_ROWS, 64, 2, 64, 3)[:, :, 1] == 0).all()
    full = np.ones((2, 8, 8), bool)
    canvas = np.arange(5 * 8 * 16 * 3, dtype=np.uint32).astype(np.uint8).reshape(40, 16, 3)
    assert np.array_equal(pad_lsb(canvas, full), canvas)


@pytest.mark.parametrize("codec", ["hevc", "vp9"])
def test_decoded_mask_and_msb_are_identical_with_and_without_padding(codec):
    perf = SyntheticPerformer("tiny")
    frames = [perf.frame(i) for i in range(3)]
    decoded = {}
    for padding in (False, True):
        enc = StreamEncoder(2, 64, 64, codec=codec, qp=28, gop=30, padding=padding)
        dec = StreamDecoder(enc.header)
        assert enc.header.extra["padding"] == ("push-pull" if padding else "none")
        out = []
        for m in frames:
            (b,) = enc.encode(m)
            msb, lsb = enc.last_canvases
            ref_msb, ref_lsb = pack(enc.last_codes, m.mask, enc.fold)
            assert np.array_equal(msb, ref_msb), "the MSB canvas is never padded"
            valid = canvas_mask(m.mask, LSB_ROWS)
            assert np.array_equal(lsb[valid], ref_lsb[valid])
            assert padding == bool((lsb[~valid] != ref_lsb[~valid]).any())
            (pl,) = dec.decode(parse_record(b)[0])
            fr = reassemble(pl, enc.header)
            out.append((pl.msb, fr.view, fr.pixel))
        decoded[padding] = out
    for (msb_a, view_a, pix_a), (msb_b, view_b, pix_b) in zip(decoded[False], decoded[True]):
        assert np.array_equal(msb_a, msb_b) and np.array_equal(view_a, view_b) and np.array_equal(pix_a, pix_b)
