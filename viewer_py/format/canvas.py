"""Split-byte canvases: the paper's tile layout (docs/FORMAT.md section 4).

Mirrors shaders/wgsl/reassemble.wgsl (the browser reads the same tiles); the layout and the
fold rule must agree exactly, tests/test_browser_parity.py checks it.

MSB canvas, uint8 gray, 3 rows x N columns of H x W tiles: rows = high bytes of X, Y, Z;
column i = view i.
LSB canvas, uint8 3-channel (the three planes of a 4:4:4 frame, no colour matrix),
5 rows x N columns:

    row 0: X low, Y low, Z low        row 3: red, green, blue
    row 1: scale x, y, z              row 4: q w, opacity, 0 (padding)
    row 2: q x, q y, q z

pack() leaves empty pixels 0 everywhere; MSB_X == 0 identifies them (valid X codes are
>= 256) and is the only byte a decoder may read about them: the encoder then fills the
empty LSB pixels smoothly (format/padding.py), which is cheaper to code.
Fold (optional flag): a low byte is stored inverted (255 - low) when its high byte is odd,
which turns the saw-tooth of a smooth 16-bit ramp into a continuous triangle wave.
"""
from __future__ import annotations

import numpy as np

from .quantize import Codes

MSB_ROWS = 3
LSB_ROWS = 5


def canvas_shapes(views: int, height: int, width: int) -> tuple[tuple[int, int], tuple[int, int, int]]:
    """(MSB (rows, cols), LSB (rows, cols, 3)) canvas shapes."""
    return (MSB_ROWS * height, views * width), (LSB_ROWS * height, views * width, 3)


def fold_low_bytes(high: np.ndarray, low: np.ndarray) -> np.ndarray:
    """Fold (and, applied again, unfold) low bytes: invert where the high byte is odd."""
    return (low ^ ((high & 1) * np.uint8(255))).astype(np.uint8, copy=False)  # 255 - low == low ^ 255 for bytes


def _tiles_to_canvas(tiles: np.ndarray) -> np.ndarray:
    """(rows, N, H, W[, C]) -> (rows*H, N*W[, C])."""
    r, n, h, w = tiles.shape[:4]
    rest = tiles.shape[4:]
    return tiles.transpose(0, 2, 1, 3, *range(4, tiles.ndim)).reshape(r * h, n * w, *rest)


def _canvas_to_tiles(canvas: np.ndarray, rows: int, views: int) -> np.ndarray:
    """(rows*H, N*W[, C]) -> (rows, N, H, W[, C])."""
    h, w = canvas.shape[0] // rows, canvas.shape[1] // views
    rest = canvas.shape[2:]
    return canvas.reshape(rows, h, views, w, *rest).transpose(0, 2, 1, 3, *range(4, canvas.ndim + 2))


def pack(codes: Codes, mask: np.ndarray, fold: bool) -> tuple[np.ndarray, np.ndarray]:
    """Codes of the valid Gaussians (rows in ``np.nonzero(mask)`` order: view-major,
    row-major) -> (MSB (3H, NW), LSB (5H, NW, 3)) uint8 canvases. Empty pixels are 0."""
    n, h, w = mask.shape
    v, y, x = np.nonzero(mask)
    if len(v) != codes.position.shape[0]:
        raise ValueError(f"{codes.position.shape[0]} codes for {len(v)} valid pixels")
    # flat pixel index in tile row 0 (y * NW + v * W + x); tile row r is r * H * NW further
    flat = y.astype(np.intp) * (n * w) + v.astype(np.intp) * w + x
    tile = h * n * w
    msb = np.zeros((MSB_ROWS * h, n * w), np.uint8)
    lsb = np.zeros((LSB_ROWS * h, n * w, 3), np.uint8)
    high = (codes.position >> 8).astype(np.uint8)
    low = (codes.position & 0xFF).astype(np.uint8)
    if fold:
        low = fold_low_bytes(high, low)
    msb_px, lsb_px = msb.reshape(-1), lsb.reshape(-1, 3)
    for axis in range(3):
        msb_px[flat + axis * tile] = high[:, axis]
    lsb_px[flat] = low
    lsb_px[flat + tile] = codes.scale
    lsb_px[flat + 2 * tile] = codes.rotation[:, 1:4]
    lsb_px[flat + 3 * tile] = codes.color
    lsb_px[flat + 4 * tile, 0] = codes.rotation[:, 0]
    lsb_px[flat + 4 * tile, 1] = codes.opacity
    return msb, lsb


def unpack(msb: np.ndarray, lsb_planes: np.ndarray, views: int, fold: bool) -> tuple[np.ndarray, Codes]:
    """Decoded planes -> (mask (N,H,W), per-pixel Codes shaped (N,H,W,...)).

    ``msb``: (3H, NW) uint8. ``lsb_planes``: (3, 5H, NW) uint8, planar as a decoder
    returns them (``np.moveaxis(lsb, -1, 0)`` of a packed canvas)."""
    lsb = np.moveaxis(lsb_planes, 0, -1)
    hi = _canvas_to_tiles(msb, MSB_ROWS, views)  # (3,N,H,W)
    lt = _canvas_to_tiles(lsb, LSB_ROWS, views)  # (5,N,H,W,3)
    mask = hi[0] != 0
    high = np.moveaxis(hi, 0, -1)  # (N,H,W,3)
    low = lt[0]
    if fold:
        low = fold_low_bytes(high, low)
    position = (high.astype(np.uint16) << 8) | low.astype(np.uint16)
    rotation = np.concatenate([lt[4][..., :1], lt[2]], axis=-1)
    return mask, Codes(position, lt[1].copy(), rotation, lt[3].copy(), lt[4][..., 1].copy())


def unpack_valid(msb: np.ndarray, lsb_planes: np.ndarray, views: int, fold: bool):
    """Like :func:`unpack` but returns only the valid pixels, compacted in view-major,
    row-major order: (view uint8 (M,), pixel uint32 (M,), Codes with rows = Gaussians).

    Vectorised and gather-based (flat indices into the canvases, no per-pixel unpacking):
    this runs on every decoded frame, so it is kept well under the video decode time."""
    h = msb.shape[0] // MSB_ROWS
    w = msb.shape[1] // views
    stride = msb.shape[1]  # N * W
    # MSB X row as contiguous (N,H,W): the empty-pixel rule reads only this lossless byte.
    msb_x = np.ascontiguousarray(msb[:h].reshape(h, views, w).transpose(1, 0, 2))
    flat = np.flatnonzero(msb_x)  # (v*H + y)*W + x, already in view-major, row-major order
    v, rem = np.divmod(flat, h * w)
    y, x = np.divmod(rem, w)
    idx = y * stride + v * w + x  # flat index into one canvas tile row
    tile = h * stride
    msb_flat = msb.reshape(-1)
    planes = lsb_planes.reshape(3, -1)

    def gather(flat_canvas, tile_row):
        return flat_canvas.take(idx + tile_row * tile)

    # Attributes are gathered into contiguous rows (structure of arrays) and handed out as
    # (M, k) transposed views: the per-row arithmetic downstream stays contiguous.
    m = idx.shape[0]
    high = np.empty((3, m), np.uint8)
    low = np.empty((3, m), np.uint8)
    for r in range(3):
        high[r] = gather(msb_flat, r)
        low[r] = gather(planes[r], 0)
    if fold:
        low ^= (high & 1) * np.uint8(255)  # 255 - low where the high byte is odd
    position = ((high.astype(np.uint16) << 8) | low).T
    scale = np.stack([gather(planes[c], 1) for c in range(3)]).T
    rotation = np.stack([gather(planes[0], 4), gather(planes[0], 2), gather(planes[1], 2), gather(planes[2], 2)]).T
    color = np.stack([gather(planes[c], 3) for c in range(3)]).T
    opacity = gather(planes[1], 4)
    codes = Codes(position, scale, rotation, color, opacity)
    return v.astype(np.uint8), (y * w + x).astype(np.uint32), codes
