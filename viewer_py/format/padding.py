"""Padding of empty canvas pixels (docs/FORMAT.md section 3, "Padding").

The mask is exact from the lossless MSB X row (``MSB_X == 0`` means empty), so every LSB
byte of an empty pixel is free: the decoder never reads it. Left at 0, the silhouettes are
sharp edges (a white shirt next to 0 is a 255-step) that cost bits and ring into the valid
pixels. Filled with a smooth extension of the valid neighbours (push-pull, as MPEG V-PCC
pads its attribute images), they cost almost nothing and predict well across frames.

Push-pull: a pyramid of mask-weighted 2x2 averages (push), then every empty pixel takes the
value of the first coarser level that has data, upsampled (pull). Valid pixels keep their
exact values; each tile (one view, one canvas row, one channel) is filled from itself only.

Blocks (the default): push-pull runs only inside the 8 x 8 blocks (x265's smallest coding
unit here, aligned with its grid when the tile sides are multiples of 8) that hold a valid
pixel, each block from its own pixels; blocks without one stay 0. About 89% of a canvas is
such blocks: left at one constant that never changes, x265 codes them flat in keyframes
and skips them at once in P-frames, where a fill that follows the silhouette from frame to
frame keeps its motion search and transforms busy; and the fill touches a tenth of the
canvas (docs/RATE_DISTORTION.md, "Round 3").
"""
from __future__ import annotations

import numpy as np

from .canvas import LSB_ROWS


def _halve(a: np.ndarray) -> np.ndarray:
    """Sums of 2x2 blocks over axes 1 (rows) and 3 (columns) of planar (K, H, N, W); odd
    sides get one more row/column of zeros (weight 0) first. Planar, so every inner loop
    runs along W (an interleaved C=3 axis innermost makes numpy's loops 3 long and slow)."""
    k, hh, n, ww = a.shape
    if hh % 2 or ww % 2:
        a = np.pad(a, ((0, 0), (0, hh % 2), (0, 0), (0, ww % 2)))
    rows = a[:, 0::2] + a[:, 1::2]
    return rows[..., 0::2] + rows[..., 1::2]


def _upsample(coarse: np.ndarray, hh: int, ww: int) -> np.ndarray:
    """Planar (K, h, N, w) -> (K, hh, N, ww), each value into its 2x2 block (nearest), by
    strided assignments (np.repeat copies element by element)."""
    k, h, n, w = coarse.shape
    cols = np.empty((k, h, n, 2 * w), coarse.dtype)
    cols[..., 0::2] = coarse
    cols[..., 1::2] = coarse
    up = np.empty((k, 2 * h, n, 2 * w), coarse.dtype)
    up[:, 0::2] = cols
    up[:, 1::2] = cols
    return up[:, :hh, :, :ww]


def push_pull(planes: np.ndarray, mask: np.ndarray) -> None:
    """Fill, in place, the empty pixels of ``planes``: uint8 (R, H, N, W, C) in canvas
    layout (R tile rows, N views, C channels), 0 where ``mask`` (1, H, N, W, 1) is False
    (as canvas.pack leaves them). Pixels where the mask is set are not written.

    Level 0 -> 1 runs in integers on the interleaved canvas (the empty pixels are already 0,
    so the premultiplied sum is a plain sum); the coarser levels, a quarter of the data and
    less, in planar float32 (R*C, H, N, W): this runs on every frame of a live encode."""
    r, hh, n, ww, c = planes.shape
    m = mask[..., 0]  # (1, H, N, W)
    # level 1: 2x2 sums of the interleaved canvas, rows then columns as the two halves of
    # (W/2, 2C), in uint16 (4 x 255 fits)
    src = planes if hh % 2 == 0 and ww % 2 == 0 else np.pad(planes, ((0, 0), (0, hh % 2), (0, 0), (0, ww % 2), (0, 0)))
    rows = np.add(src[:, 0::2], src[:, 1::2], dtype=np.uint16)
    pairs = rows.reshape(r, rows.shape[1], n, rows.shape[3] // 2, 2 * c)
    acc = np.empty((r, c) + pairs.shape[1:4], np.float32)  # planar (R, C, H/2, N, W/2)
    for ch in range(c):
        np.add(pairs[..., ch], pairs[..., c + ch], out=acc[:, ch], dtype=np.float32)
    acc = acc.reshape(r * c, *acc.shape[2:])
    weight = _halve(m.astype(np.float32))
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
            np.copyto(acc, _upsample(filled, acc.shape[1], acc.shape[3]), where=weight == 0)
        filled = acc
    # means of bytes lie in 0..255: adding 0.5 and truncating rounds them
    fill = np.add(filled, np.float32(0.5), out=filled).astype(np.uint8)
    # level 0: back to interleaved at level 1's size, then upsampled with each pixel's C
    # bytes as one (void) element, so the copies move whole pixels
    fill = np.ascontiguousarray(fill.reshape(r, c, *fill.shape[1:]).transpose(0, 2, 3, 4, 1))
    up = np.empty((r, 2 * fill.shape[1], n, 2 * fill.shape[3], c), np.uint8)
    px = np.dtype((np.void, c))
    src, dst = fill.view(px)[..., 0], up.view(px)[..., 0]
    dst[:, 0::2, :, 0::2] = src
    dst[:, 0::2, :, 1::2] = src
    up[:, 1::2] = up[:, 0::2]
    up = up[:, :hh, :, :ww]
    # written where the mask is empty: a bitwise select with a 0/255 mask (np.copyto's
    # where=, with the mask broadcast over C, is 3x slower)
    empty = np.repeat(~mask, c, axis=4).view(np.uint8)
    np.negative(empty, out=empty)  # True -> 255
    up ^= planes
    up &= empty
    planes ^= up


# x265's smallest coding unit in the data tuning (min-cu-size=8): the grid of the fill
PAD_BLOCK = 8


def _pad_blocks(planes: np.ndarray, mask: np.ndarray, b: int) -> None:
    """Push-pull inside each b x b block of ``planes`` (R, H, N, W, C) that holds valid and
    empty pixels (``mask`` (N, H, W); H and W multiples of b); empty blocks are left alone."""
    r, h, n, w, c = planes.shape
    blocks = planes.reshape(r, h // b, b, n, w // b, b, c)
    bm = mask.reshape(n, h // b, b, w // b, b)
    vi, yi, xi = np.nonzero(bm.any(axis=(2, 4)) & ~bm.all(axis=(2, 4)))
    if not len(vi):
        return
    # the K mixed blocks side by side as K "views" of b x b tiles: (R, b, K, b, C)
    sel = np.ascontiguousarray(blocks[:, yi, :, vi, xi].transpose(1, 2, 0, 3, 4))
    push_pull(sel, np.ascontiguousarray(bm[vi, yi, :, xi].transpose(1, 0, 2))[None, :, :, :, None])
    blocks[:, yi, :, vi, xi] = sel.transpose(2, 0, 1, 3, 4)


def pad_lsb(lsb: np.ndarray, mask: np.ndarray, inplace: bool = False, block: int = PAD_BLOCK) -> np.ndarray:
    """A packed LSB canvas (canvas.pack) -> the same canvas with empty pixels filled smoothly
    (``inplace``: in ``lsb`` itself, else in a copy). ``block``: push-pull inside the blocks
    of that size that hold a valid pixel, the others left 0 (0: over whole tiles, as the
    first padding did; kept for measuring).

    Only bytes of pixels the mask marks empty change. The padding channel (row 4, channel 2)
    is 0 in every valid pixel, so its fill is 0 too. The MSB canvas is not padded: it is
    coded losslessly, where a flat 0 costs least (measured: push-pull filling of its Y and
    Z rows doubled the MSB stream; docs/RATE_DISTORTION.md), and its X row carries the
    empty rule."""
    n, h, w = mask.shape
    out = lsb if inplace else lsb.copy()
    if mask.all() or not mask.any():
        return out
    planes = out.reshape(LSB_ROWS, h, n, w, 3)
    if not block:
        push_pull(planes, np.ascontiguousarray(mask.transpose(1, 0, 2))[None, :, :, :, None])
    elif h % block or w % block:
        # tiles that are not whole blocks: pad an extended copy (the extension empty)
        hb, wb = -(-h // block) * block, -(-w // block) * block
        big = np.zeros((LSB_ROWS, hb, n, wb, 3), np.uint8)
        big[:, :h, :, :w] = planes
        big_mask = np.zeros((n, hb, wb), bool)
        big_mask[:, :h, :w] = mask
        _pad_blocks(big, big_mask, block)
        planes[...] = big[:, :h, :, :w]
    else:
        _pad_blocks(planes, mask, block)
    return out
