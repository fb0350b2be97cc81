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
    """Sum of 2x2 blocks over axes 1 (rows) and 3 (columns) of (R, H, N, W, C); odd sides
    get one more row/column of zeros (weight 0) first."""
    hh, ww = a.shape[1], a.shape[3]
    if hh % 2 or ww % 2:
        a = np.pad(a, ((0, 0), (0, hh % 2), (0, 0), (0, ww % 2), (0, 0)))
    return a[:, 0::2, :, 0::2] + a[:, 1::2, :, 0::2] + a[:, 0::2, :, 1::2] + a[:, 1::2, :, 1::2]


def _pull(dst: np.ndarray, coarse: np.ndarray, where: np.ndarray) -> None:
    """dst[where] = coarse upsampled 2x (nearest), written phase by phase (the four pixels
    of each 2x2 block) so that no full-size temporary is made."""
    for dy in (0, 1):
        for dx in (0, 1):
            d = dst[:, dy::2, :, dx::2]
            np.copyto(d, coarse[:, : d.shape[1], :, : d.shape[3]], where=where[:, dy::2, :, dx::2])


def push_pull(planes: np.ndarray, mask: np.ndarray) -> None:
    """Fill, in place, the empty pixels of ``planes``: uint8 (R, H, N, W, C) in canvas
    layout (R tile rows, N views, C channels), 0 where ``mask`` (1, H, N, W, 1) is False
    (as canvas.pack leaves them). Pixels where the mask is set are not written.

    Level 0 -> 1 runs in integers (the empty pixels are already 0, so the premultiplied sum
    is a plain sum); the coarser levels, a quarter of the data and less, in float32, in
    place: this runs on every frame of a live encode."""
    hh, ww = planes.shape[1], planes.shape[3]
    big = planes
    if hh % 2 or ww % 2:
        big = np.zeros((planes.shape[0], hh + hh % 2, planes.shape[2], ww + ww % 2, planes.shape[4]), np.uint8)
        big[:, :hh, :, :ww] = planes
    acc = np.add(big[:, 0::2, :, 0::2], big[:, 1::2, :, 0::2], dtype=np.uint16)
    acc += big[:, 0::2, :, 1::2]
    acc += big[:, 1::2, :, 1::2]
    acc = acc.astype(np.float32)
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
            _pull(acc, filled, weight == 0)
        filled = acc
    fill = np.clip(np.floor(filled + np.float32(0.5)), 0, 255).astype(np.uint8)
    _pull(planes, fill, ~mask)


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
