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


def _double(a: np.ndarray, hh: int, ww: int) -> np.ndarray:
    """Nearest-neighbour 2x upsampling of axes 1 and 3, cropped to hh x ww."""
    return a.repeat(2, axis=1)[:, :hh].repeat(2, axis=3)[:, :, :, :ww]


def push_pull(planes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Fill the empty pixels of ``planes``: uint8 (R, H, N, W, C) in canvas layout (R tile
    rows, N views, C channels), 0 where ``mask`` (1, H, N, W, 1) is False (as canvas.pack
    leaves them). Returns uint8, equal to ``planes`` where the mask is set.

    Level 0 -> 1 runs in integers (the empty pixels are already 0, so the premultiplied sum
    is a plain sum); the coarser levels, a quarter of the data, in float32."""
    hh, ww = planes.shape[1], planes.shape[3]
    acc = _halve(planes.astype(np.uint16)).astype(np.float32)
    weight = _halve(mask.astype(np.uint8)).astype(np.float32)
    levels = []  # (premultiplied sums, weights), level 1 first
    while True:
        levels.append((acc, weight))
        if (weight.shape[1] == 1 and weight.shape[3] == 1) or (weight > 0).all():
            break
        acc, weight = _halve(acc), _halve(weight)
    filled = None
    for acc, weight in reversed(levels):
        value = acc / np.maximum(weight, np.float32(1e-12))
        if filled is not None:
            value = np.where(weight > 0, value, _double(filled, weight.shape[1], weight.shape[3]))
        filled = value
    fill = np.clip(np.floor(filled + 0.5), 0, 255).astype(np.uint8)
    return np.where(mask, planes, _double(fill, hh, ww))


def pad_lsb(lsb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A packed LSB canvas (canvas.pack) -> the same canvas with empty pixels filled smoothly.

    Only bytes of pixels the mask marks empty change. The padding channel (row 4, channel 2)
    is 0 in every valid pixel, so its fill is 0 too. The MSB canvas is not padded: it is
    coded losslessly, where a flat 0 costs least (measured: push-pull filling of its Y and
    Z rows doubled the MSB stream; docs/RATE_DISTORTION.md), and its X row carries the
    empty rule. Returns a new array; the input is not modified."""
    n, h, w = mask.shape
    if mask.all() or not mask.any():
        return lsb.copy()
    m = np.ascontiguousarray(mask.transpose(1, 0, 2))[None, :, :, :, None]  # (1, H, N, W, 1)
    return push_pull(lsb.reshape(LSB_ROWS, h, n, w, 3), m).reshape(lsb.shape)
