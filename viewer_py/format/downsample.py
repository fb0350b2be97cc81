"""Half-resolution Gaussian maps: the maps of a half-resolution ladder rung (docs/FORMAT.md
5.3, revision 1.3), 2x fewer pixels per axis, so a quarter of the Gaussians.

Each 2x2 block of a view becomes one pixel, holding a Gaussian when any of the block's four
does:
- **the block's most opaque Gaussian is kept** (its position, rotation and opacity), not an
  average: the four may lie on different surfaces (a block across the silhouette, or across
  an arm in front of the body), and a mean position would float between them, in the air;
  the most opaque one is the one the picture showed most;
- **its scales are doubled** on every axis: the kept Gaussians are twice as far apart as
  before on the surface, so a Gaussian sized to cover its own pixel's footprint must cover
  the block's, or the performer shows the background through gaps. (Which axis is the
  surface's normal is unknown; doubling the thin one too keeps it thin beside the others);
- **its colour is the opacity-weighted mean of the block's**: what a capture at half the
  resolution would see of the patch (the performer's face and clothes keep their colours
  instead of the noise of one sample in four).

Doubled scales may pass the top of a GOP's log-scale range (the range has a 25% margin,
format/quantize.py; doubling adds ln 2): quantization clamps them there.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .maps import GaussianMaps

FACTOR = 2  # per axis
SCALE_GROWTH = 2.0  # the kept Gaussian covers the block: twice the pixel spacing


def _blocks(a: np.ndarray) -> np.ndarray:
    """(N, H, W, ...) -> (N, H/2, W/2, 4, ...): each 2x2 block's four pixels."""
    n, h, w = a.shape[:3]
    rest = a.shape[3:]
    b = a.reshape(n, h // FACTOR, FACTOR, w // FACTOR, FACTOR, *rest)
    b = np.moveaxis(b, 2, 3)  # (N, H/2, W/2, 2, 2, ...)
    return b.reshape(n, h // FACTOR, w // FACTOR, FACTOR * FACTOR, *rest)


def downsample_maps(maps: GaussianMaps) -> GaussianMaps:
    """``maps`` at half the resolution per axis (the module doc). The tile size must be a
    multiple of 2 (and of 4 for the half to be even, as the codecs' 4:2:0 carriers need)."""
    if maps.height % FACTOR or maps.width % FACTOR:
        raise ValueError(f"frame {maps.frame_index}: maps of {maps.height}x{maps.width} do not halve")
    mask = _blocks(maps.mask)  # (N, h, w, 4)
    opac = np.where(mask, _blocks(maps.opacities), -1.0)
    pick = np.argmax(opac, axis=-1)[..., None]  # the most opaque valid pixel of each block

    def kept(a: np.ndarray) -> np.ndarray:
        b = _blocks(a)
        idx = pick.reshape(*pick.shape, *([1] * (b.ndim - 4)))
        return np.take_along_axis(b, idx, axis=3)[:, :, :, 0]

    weights = (np.where(mask, _blocks(maps.opacities), 0.0) + np.where(mask, 1e-6, 0.0))[..., None]
    colors = (_blocks(maps.colors) * weights).sum(axis=3) / np.maximum(weights.sum(axis=3), 1e-12)
    return dataclasses.replace(
        maps,
        positions=kept(maps.positions),
        scales=(kept(maps.scales) * SCALE_GROWTH).astype(np.float32),
        rotations=kept(maps.rotations),
        colors=np.clip(colors, 0.0, 1.0).astype(np.float32),
        opacities=kept(maps.opacities),
        mask=mask.any(axis=-1),
        extra=dict(maps.extra),
    )
