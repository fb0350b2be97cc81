"""Padding of empty canvas pixels (docs/FORMAT.md section 3, "Padding").

The mask is exact from the lossless MSB X row (``MSB_X == 0`` means empty), so every LSB
byte of an empty pixel is free: the decoder never reads it. Left at 0, the silhouettes are
sharp edges (a white shirt next to 0 is a 255-step) that cost bits and ring into the valid
pixels. Filled with a smooth extension of the valid neighbours (push-pull, as MPEG V-PCC
pads its attribute images), they cost almost nothing and predict well across frames.

Push-pull: a pyramid of mask-weighted 2x2 averages (push), then every empty pixel takes the
value of the first coarser level that has data, upsampled (pull). Valid pixels keep their
exact values; each tile (one view, one canvas row, one channel) is filled from itself only.
"""
from __future__ import annotations

import numpy as np

from .canvas import LSB_ROWS


def _halve(a: np.ndarray) -> np.ndarray:
    """Sums of 2x2 blocks over axes 1 (rows) and 3 (columns) of (R, H, N, W, C); odd sides
    get one more row/column of zeros (weight 0) first. Rows first, then columns as the two
    halves of (W/2, 2C): numpy's inner loops stay long (a C-long inner loop is slow)."""
    r, hh, n, ww, c = a.shape
    if hh % 2 or ww % 2:
        a = np.pad(a, ((0, 0), (0, hh % 2), (0, 0), (0, ww % 2), (0, 0)))
        hh, ww = hh + hh % 2, ww + ww % 2
    rows = np.add(a[:, 0::2], a[:, 1::2], dtype=np.uint16 if a.dtype == np.uint8 else a.dtype)
    pairs = rows.reshape(r, hh // 2, n, ww // 2, 2 * c)
    return pairs[..., :c] + pairs[..., c:]


def _pull(dst: np.ndarray, coarse: np.ndarray, where: np.ndarray) -> None:
    """dst[where] = coarse upsampled 2x (nearest). ``where`` broadcasts over axis 0 only."""
    hh, ww = dst.shape[1], dst.shape[3]
    up = coarse.repeat(2, axis=1)[:, :hh].repeat(2, axis=3)[:, :, :, :ww]
    np.copyto(dst, up, where=where)


def push_pull(planes: np.ndarray, mask: np.ndarray) -> None:
    """Fill, in place, the empty pixels of ``planes``: uint8 (R, H, N, W, C) in canvas
    layout (R tile rows, N views, C channels), 0 where ``mask`` (1, H, N, W, 1) is False
    (as canvas.pack leaves them). Pixels where the mask is set are not written.

    Level 0 -> 1 runs in integers (the empty pixels are already 0, so the premultiplied sum
    is a plain sum); the coarser levels, a quarter of the data and less, in float32, in
    place: this runs on every frame of a live encode."""
    c = planes.shape[4]
    acc = _halve(planes).astype(np.float32)
    weight = _halve(mask.astype(np.uint8)).astype(np.float32)
    levels = []  # (premultiplied sums, weights), level 1 first
    while True:
        levels.append((acc, weight))
        if (weight.shape[1] == 1 and weight.shape[3] == 1) or (weight > 0).all():
            break
        acc, weight = _halve(acc), _halve(weight)
    filled = None
    for acc, weight in reversed(levels):
        acc *= np.float32(1) / np.maximum(weight, np.float32(1e-12))  # sums -> means
        if filled is not None:
            _pull(acc, filled, np.repeat(weight == 0, c, axis=4))
        filled = acc
    fill = np.clip(np.floor(filled + np.float32(0.5)), 0, 255).astype(np.uint8)
    _pull(planes, fill, np.repeat(~mask, c, axis=4))


def pad_lsb(lsb: np.ndarray, mask: np.ndarray, inplace: bool = False) -> np.ndarray:
    """A packed LSB canvas (canvas.pack) -> the same canvas with empty pixels filled smoothly
    (``inplace``: in ``lsb`` itself, else in a copy).

    Only bytes of pixels the mask marks empty change. The padding channel (row 4, channel 2)
    is 0 in every valid pixel, so its fill is 0 too. The MSB canvas is not padded: it is
    coded losslessly, where a flat 0 costs least (measured: push-pull filling of its Y and
    Z rows doubled the MSB stream; docs/RATE_DISTORTION.md), and its X row carries the
    empty rule."""
    n, h, w = mask.shape
    out = lsb if inplace else lsb.copy()
    if mask.all() or not mask.any():
        return out
    m = np.ascontiguousarray(mask.transpose(1, 0, 2))[None, :, :, :, None]  # (1, H, N, W, 1)
    push_pull(out.reshape(LSB_ROWS, h, n, w, 3), m)
    return out
