"""Quantization and split-byte packing: property-based round trips (hypothesis)."""
import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from viewer_py.format.canvas import fold_low_bytes, pack, unpack, unpack_valid
from viewer_py.format.quantize import (X_CODE_MIN, Codes, Ranges, compute_ranges, dequantize, position_step,
                                       quantize)


@st.composite
def frames(draw):
    n = draw(st.integers(1, 3))
    h = draw(st.integers(1, 6))
    w = draw(st.integers(1, 6))
    mask = draw(arrays(np.bool_, (n, h, w)))
    m = int(mask.sum())
    u16 = arrays(np.uint16, (m, 3))
    u8 = lambda shape: arrays(np.uint8, shape)  # noqa: E731
    pos = draw(u16)
    pos[:, 0] = np.maximum(pos[:, 0], X_CODE_MIN)
    rot = draw(u8((m, 4)))
    codes = Codes(pos, draw(u8((m, 3))), rot, draw(u8((m, 3))), draw(u8((m,))))
    return mask, codes


@settings(max_examples=150, deadline=None)
@given(frames(), st.booleans())
def test_pack_unpack_round_trip(frame, fold):
    mask, codes = frame
    msb, lsb = pack(codes, mask, fold)
    assert msb.shape == (3 * mask.shape[1], mask.shape[0] * mask.shape[2])
    assert lsb.shape == (5 * mask.shape[1], mask.shape[0] * mask.shape[2], 3)
    m2, full = unpack(msb, np.moveaxis(lsb, -1, 0), mask.shape[0], fold)
    assert np.array_equal(m2, mask)  # the empty-pixel rule alone recovers the mask
    view, pixel, valid = unpack_valid(msb, np.moveaxis(lsb, -1, 0), mask.shape[0], fold)
    assert valid.equals(codes)
    v, y, x = np.nonzero(mask)
    assert np.array_equal(view, v) and np.array_equal(pixel, y * mask.shape[2] + x)


@settings(max_examples=100, deadline=None)
@given(frames(), st.booleans(), st.data())
def test_lossy_lsb_never_changes_the_set_of_gaussians(frame, fold, data):
    mask, codes = frame
    msb, lsb = pack(codes, mask, fold)
    noisy = data.draw(arrays(np.uint8, lsb.shape))  # arbitrary LSB damage, MSB intact
    m2, _ = unpack(msb, np.moveaxis(noisy, -1, 0), mask.shape[0], fold)
    assert np.array_equal(m2, mask)


@given(arrays(np.uint8, 50), arrays(np.uint8, 50))
def test_fold_is_an_involution(high, low):
    assert np.array_equal(fold_low_bytes(high, fold_low_bytes(high, low)), low)


def test_fold_makes_a_ramp_continuous():
    code = np.arange(0, 4096, dtype=np.uint16)
    high, low = (code >> 8).astype(np.uint8), (code & 255).astype(np.uint8)
    plain_jumps = np.abs(np.diff(low.astype(int))).max()
    folded_jumps = np.abs(np.diff(fold_low_bytes(high, low).astype(int))).max()
    assert plain_jumps == 255 and folded_jumps == 1


finite = st.floats(-100, 100, allow_nan=False, width=32)


@settings(max_examples=100, deadline=None)
@given(arrays(np.float32, (20, 3), elements=finite), arrays(np.float32, (20, 3), elements=st.floats(0.0001220703125, 10, width=32)),
       arrays(np.float32, (20, 4), elements=st.floats(-1, 1, width=32)).filter(lambda q: (np.linalg.norm(q, axis=1) > 0.1).all()),
       arrays(np.float32, (20, 3), elements=st.floats(0, 1, width=32)), arrays(np.float32, (20,), elements=st.floats(0, 1, width=32)))
def test_quantize_dequantize_error_bounds(pos, sc, rot, col, op):
    r = compute_ranges(pos, np.log(sc.astype(np.float64)))
    codes = quantize(pos, sc, rot, col, op, r)
    assert (codes.position[:, 0] >= X_CODE_MIN).all()
    p2, s2, q2, c2, o2 = dequantize(codes, r)
    step = position_step(r)
    assert (np.abs(p2 - pos) <= step * 0.5 + 1e-5 * (1 + np.abs(pos))).all()
    lstep = (r.log_scale_max - r.log_scale_min) / 255
    assert (np.abs(np.log(s2) - np.log(sc)) <= lstep * 0.5 + 1e-4).all()
    assert np.allclose(np.linalg.norm(q2, axis=1), 1, atol=1e-5)
    qn = rot / np.linalg.norm(rot, axis=1, keepdims=True)
    qn = np.where(qn[:, :1] < 0, -qn, qn)
    assert (np.abs(np.sum(q2 * qn, axis=1)) > 0.98).all()  # same rotation, up to 8-bit precision
    assert (np.abs(c2 - col) <= 0.5 / 255 + 1e-6).all() and (np.abs(o2 - op) <= 0.5 / 255 + 1e-6).all()


def test_rotation_sign_is_fixed():
    q = np.array([[-0.5, 0.5, 0.5, 0.5]], np.float32)
    c = quantize(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), q, np.zeros((1, 3), np.float32),
                 np.zeros(1, np.float32), Ranges((-1, -1, -1), (1, 1, 1), -1, 1))
    _, _, q2, _, _ = dequantize(c, Ranges((-1, -1, -1), (1, 1, 1), -1, 1))
    assert q2[0, 0] > 0 and np.allclose(q2[0], -q[0], atol=0.01)


def test_ranges_cover_their_data_after_float32_rounding():
    pos = np.array([[1e6 + 0.1, -3.3, 7.7], [1e6 + 0.2, 4.4, 7.8]], np.float32)
    r = compute_ranges(pos, np.log(np.array([[0.01] * 3, [0.02] * 3])), margin=0.0)
    assert r.contains(pos, np.log(np.array([[0.01] * 3, [0.02] * 3])))
