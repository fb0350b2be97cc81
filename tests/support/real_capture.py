"""A short sequence made of a real 3DGS capture (tests/assets/donut_3dgs.ply, licence beside
it), and the speck count of a ladder's top rung on it (docs/RATE_DISTORTION.md "Specks").

The capture is one trained scene; the sequence moves it: each frame rotated a little about
the vertical axis through its centre and shifted a little sideways, written as one PLY per
frame, then imported through the ordinary sequence path (``tele360 import-ply`` on several
files, viewer_py/interop.py import_scenes). The Gaussians' colours, opacities, scales and
neighbourhoods are the capture's: the texture a real capture gives the LSB canvas, which the
synthetic performer's smooth colours do not.

Specks: |decoded - encoded| colour (worst of R, G, B) and opacity codes, worst of the two.
The encoded codes are those of a lossless import of the same files (LSB QP 0: the decoded
codes are exactly the quantized ones; the same layout and ranges, as the import is
deterministic), compared Gaussian for Gaussian (same views and pixels: the MSB is lossless
in both).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DONUT = Path(__file__).resolve().parents[1] / "assets" / "donut_3dgs.ply"
TURN_DEG = 1.5  # per frame, about the vertical axis
SHIFT = 0.01  # per frame, of the capture's extent, along x


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions, ``a`` (4,) times each row of ``b``."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def write_donut_sequence(folder: Path, frames: int) -> list[Path]:
    """``frames`` PLY files in ``folder``: the capture turned by TURN_DEG and shifted by SHIFT
    of its extent per frame."""
    from viewer_py.format.ply import read_ply, write_ply

    g = read_ply(DONUT)
    centre = g.positions.mean(axis=0)
    extent = float(np.ptp(g.positions, axis=0).max())
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(frames):
        a = np.radians(TURN_DEG * k)
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        q = np.array([np.cos(a / 2), 0, np.sin(a / 2), 0])
        moved = g.subset(np.arange(len(g)))
        moved.positions = ((g.positions - centre) @ rot.T + centre + [SHIFT * extent * k, 0, 0]).astype(np.float32)
        moved.rotations = _quat_mul(q, g.rotations.astype(np.float64)).astype(np.float32)
        path = folder / f"donut_{k:03d}.ply"
        write_ply(path, moved)
        out.append(path)
    return out


def import_ladder(files: list[Path], out: Path, rungs, **kwargs) -> dict:
    from viewer_py.interop import import_scenes

    return import_scenes(files, out, rungs=rungs, **kwargs)


def top_rung_specks(ladder: Path, lossless: Path) -> dict:
    """Rung 0 of ``ladder`` against the lossless import ``lossless`` of the same files."""
    from viewer_py.decode.frames import iter_recording

    worst = []
    for got, want in zip(iter_recording(ladder, rung=0), iter_recording(lossless), strict=True):
        assert np.array_equal(got.view, want.view) and np.array_equal(got.pixel, want.pixel), \
            f"frame {got.frame_index}: the two imports laid the Gaussians out differently"
        col = np.abs(got.codes.color.astype(int) - want.codes.color).max(axis=1)
        op = np.abs(got.codes.opacity.astype(int) - want.codes.opacity)
        worst.append(np.maximum(col, op))
    w = np.concatenate(worst)
    return {"gaussians": int(len(w)), "frames": len(worst), "over_8": int((w > 8).sum()),
            "over_16": int((w > 16).sum()), "over_32": int((w > 32).sum()), "max": int(w.max()),
            "per_100k_over_32": float((w > 32).sum() / len(w) * 1e5)}
