"""The GPU's integer codes as a viewer page reads them back (``window.tele360.readbackCodes``,
docs/BROWSER.md), carried to Python as base64, against viewer_py's decoding of the same frame.

    out = run_js(page, "... const c = await t.readbackCodes(); " + CODES_JS + " return {...codesOut(c)};")
    assert_readback(out, expected_of(decoded_frame), what="frame 80")
"""
from __future__ import annotations

import base64

import numpy as np

# JS: codesOut(c) -> {count, views, pixels, positions, scales, rotations, colors, opacities} as base64
CODES_JS = """
const b64 = (a) => { const u = new Uint8Array(a.buffer, a.byteOffset, a.byteLength); let x = '';
  for (let i = 0; i < u.length; i += 0x8000) x += String.fromCharCode.apply(null, u.subarray(i, i + 0x8000));
  return btoa(x); };
const codesOut = (c) => ({count: c.count, positions: b64(c.positions), scales: b64(c.scales), rotations: b64(c.rotations),
  colors: b64(c.colors), opacities: b64(c.opacities), views: b64(c.views), pixels: b64(c.pixels)});
"""

# name in the page's output: (dtype, columns)
FIELDS = {"views": (np.uint8, None), "pixels": (np.uint32, None), "positions": (np.uint16, 3),
          "scales": (np.uint8, 3), "rotations": (np.uint8, 4), "colors": (np.uint8, 3), "opacities": (np.uint8, None)}


def b64_array(s: str, dtype, cols: int | None = None) -> np.ndarray:
    a = np.frombuffer(base64.b64decode(s), dtype=dtype)
    return a.reshape(-1, cols) if cols else a


def readback_arrays(out: dict) -> dict[str, np.ndarray]:
    """The page's base64 fields as arrays (FIELDS)."""
    return {k: b64_array(out[k], dt, cols) for k, (dt, cols) in FIELDS.items()}


def expected_of(frame) -> dict[str, np.ndarray]:
    """viewer_py's decoded frame (``.view``, ``.pixel``, ``.codes``) in the page's names."""
    c = frame.codes
    return {"views": frame.view, "pixels": frame.pixel, "positions": c.position, "scales": c.scale,
            "rotations": c.rotation, "colors": c.color, "opacities": c.opacity}


def assert_readback(out: dict, expected: dict[str, np.ndarray], what: str = "", explain=None) -> None:
    """Every field equal, the count first; ``explain(name)``: more for a failure's message."""
    n = len(expected["views"])
    assert out["count"] == n, f"{what}: {out['count']} Gaussians in the browser, {n} in viewer_py"
    got = readback_arrays(out)
    for name in FIELDS:
        if not np.array_equal(got[name], expected[name]):
            diff = np.flatnonzero((got[name] != expected[name]).reshape(n, -1).any(axis=1)) \
                if got[name].shape == expected[name].shape else None
            where = f"{len(diff)} of {n} differ (first {diff[:5].tolist()})" if diff is not None else \
                f"shapes {got[name].shape} vs {expected[name].shape}"
            raise AssertionError(f"{what}: {name} differ from viewer_py's: {where}"
                                 + (f"; {explain(name)}" if explain else ""))
