"""Gaussians: the compact, renderer-facing arrays (one row per Gaussian).

Decoding a frame record ends here (viewer_py/decode/reassemble.py), so do the PLY importer
and the synthetic performer's helpers; every renderer starts from here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Gaussians:
    positions: np.ndarray  # float32 (M,3) world coordinates
    scales: np.ndarray  # float32 (M,3) standard deviations (linear)
    rotations: np.ndarray  # float32 (M,4) unit quaternion (w,x,y,z)
    colors: np.ndarray  # float32 (M,3) RGB in [0,1]
    opacities: np.ndarray  # float32 (M,) in [0,1]
    view: np.ndarray | None = None  # uint8 (M,) input view each came from
    pixel: np.ndarray | None = None  # uint32 (M,) y * W + x within that view's map

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def subset(self, index: np.ndarray) -> "Gaussians":
        return Gaussians(
            self.positions[index], self.scales[index], self.rotations[index],
            self.colors[index], self.opacities[index],
            None if self.view is None else self.view[index],
            None if self.pixel is None else self.pixel[index],
        )

    @classmethod
    def concat(cls, parts: list["Gaussians"]) -> "Gaussians":
        def cat(name):
            arrs = [getattr(p, name) for p in parts]
            return None if any(a is None for a in arrs) else np.concatenate(arrs)
        return cls(*(cat(n) for n in ("positions", "scales", "rotations", "colors", "opacities", "view", "pixel")))

    @classmethod
    def from_maps(cls, maps) -> "Gaussians":
        """The valid pixels of a GaussianMaps frame, view-major then row-major order
        (the same order decoding produces)."""
        m = maps.mask
        v, y, x = np.nonzero(m)
        return cls(
            maps.positions[m].astype(np.float32),
            maps.scales[m].astype(np.float32),
            maps.rotations[m].astype(np.float32),
            maps.colors[m].astype(np.float32),
            maps.opacities[m].astype(np.float32),
            v.astype(np.uint8),
            (y * maps.width + x).astype(np.uint32),
        )
