"""Reassembly: decoded planes -> integer codes of the valid Gaussians -> float Gaussians.

Mirrors shaders/wgsl/reassemble.wgsl. The integer part (empty-pixel rule, uint16 = MSB << 8
| LSB with the fold flag, compaction order) must agree exactly with the browser; the golden
vectors in tests/golden/ pin it for both.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..codec.decoder import DecodedPlanes
from ..format.canvas import unpack_valid
from ..format.gaussians import Gaussians
from ..format.quantize import Codes, Ranges, dequantize
from ..format.records import FrameRecord, StreamHeader


@dataclass
class DecodedFrame:
    """One decoded frame: the record's metadata, the valid Gaussians' codes, and (lazily)
    their float attributes."""

    record: FrameRecord
    header: StreamHeader
    view: np.ndarray  # uint8 (M,)
    pixel: np.ndarray  # uint32 (M,) y * W + x
    codes: Codes

    @property
    def frame_index(self) -> int:
        return self.record.frame_index

    @property
    def ranges(self) -> Ranges:
        return self.record.ranges

    @property
    def cameras(self) -> np.ndarray:
        return self.record.cameras

    def __len__(self) -> int:
        return int(self.view.shape[0])

    def gaussians(self) -> Gaussians:
        pos, sc, rot, col, op = dequantize(self.codes, self.record.ranges)
        return Gaussians(pos, sc, rot, col, op, self.view, self.pixel)

    def to_maps(self):
        """Back to per-view Gaussian maps (the npz input format), empty pixels zero."""
        from ..format.maps import GaussianMaps

        h = self.header
        n, hh, ww = h.views, h.tile_height, h.tile_width
        g = self.gaussians()
        mask = np.zeros((n, hh, ww), bool)
        y, x = self.pixel // ww, self.pixel % ww
        mask[self.view, y, x] = True

        def grid(vals, c):
            a = np.zeros((n, hh, ww, c) if c else (n, hh, ww), np.float32)
            a[self.view, y, x] = vals
            return a

        rot = grid(g.rotations, 4)
        rot[~mask] = (1, 0, 0, 0)
        sc = grid(g.scales, 3)
        sc[~mask] = 1.0
        return GaussianMaps(grid(g.positions, 3), sc, rot, grid(g.colors, 3), grid(g.opacities, 0), mask,
                            self.record.cameras.astype(np.float32), frame_index=self.record.frame_index,
                            timestamp=self.record.timestamp)


def reassemble(planes: DecodedPlanes, header: StreamHeader) -> DecodedFrame:
    view, pixel, codes = unpack_valid(planes.msb, planes.lsb, header.views, header.fold)
    return DecodedFrame(planes.record, header, view, pixel, codes)
