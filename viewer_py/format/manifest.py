"""The manifest of a published recording (``manifest.json``, docs/FORMAT.md section 10).
Mirrors: web/transport/static_recording.js (MANIFEST_FORMAT, MANIFEST_VERSION, checkManifest).
What a player needs to play a recording from a static file host without a server of ours.

It names, per playable stream (one per codec rendition and ladder rung), the recording file,
the byte range of its stream header record and a keyframe table: for every GOP its first
frame, its frame count and the byte range that holds its records (from the end of the
previous GOP to the end of its last frame: the audio records before its frames included). A player fetches the header and the first GOP in one Range request (they
are contiguous), and any other GOP by its row, so a seek costs one request of one GOP.

In the ``segments`` layout every GOP (and the header) is also a file of its own
(``url`` in its row), for hosts that ignore Range requests; the bytes are the same.

Versioned by ``manifest_version``: a reader refuses another version, ignores unknown keys.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .recording import RecordingReader

MANIFEST_FORMAT = "tele360-manifest"
MANIFEST_VERSION = 1
LAYOUTS = ("ranges", "segments")


class ManifestError(ValueError):
    """A manifest that is not one, or does not describe its folder."""


def keyframe_table(reader: RecordingReader) -> list[dict]:
    """One row per GOP of ``reader``'s recording: {frame, last_frame, frames, offset, length}.
    The rows tile the file after the header: a GOP's bytes run from the end of the previous
    GOP's last frame (the first: the header's end) to the end of its own last frame (the
    last: the file's end), so they hold the audio records that go with its frames, which lie
    before each frame (docs/FORMAT.md 5.4 and 6)."""
    idx = reader.index
    keys = [int(k) for k in reader.keyframe_positions]
    if not keys or keys[0] != 0:
        raise ManifestError(f"{reader.path}: the first frame record is not a keyframe (a player starts at one)")
    size = Path(reader.path).stat().st_size
    rows = []
    start = len(reader.header.to_bytes())
    for i, k in enumerate(keys):
        end_pos = keys[i + 1] if i + 1 < len(keys) else len(idx)
        last = idx[end_pos - 1]
        end = int(last["offset"]) + int(last["length"]) if i + 1 < len(keys) else size
        rows.append({"frame": int(idx[k]["frame_index"]), "last_frame": int(last["frame_index"]),
                     "frames": end_pos - k, "offset": start, "length": end - start})
        start = end
    return rows


def stream_entry(reader: RecordingReader, url: str, *, rung: int | None = None) -> dict:
    """The manifest's entry for one playable recording (a frame-record stream) at ``url``
    (relative to the manifest)."""
    h = reader.header
    size = Path(reader.path).stat().st_size
    header_len = len(h.to_bytes())
    audio = (h.extra or {}).get("audio")
    frames = len(reader)
    duration = frames / h.fps if h.fps > 0 else 0.0
    return {
        "codec": h.codec, "codec_strings": dict(h.codec_strings), "rung": rung,
        "lsb_qp": h.lsb_qp, "url": url, "index_url": url + ".idx", "bytes": size,
        "bitrate_bps": round((size - header_len) * 8 / duration) if duration else 0,
        "header": {"offset": 0, "length": header_len},
        "keyframes": keyframe_table(reader),
        # the sound's parameters (docs/FORMAT.md 5.4: codec, rate, channels) where the
        # recording has audio records; None: none
        "audio": dict(audio) if isinstance(audio, dict) else None,
    }


def build_manifest(name: str, streams: list[dict], reader: RecordingReader, *, layout: str, poster: dict,
                   camera: str | None = None, files: list[str] | None = None) -> dict:
    """The manifest: the stream geometry and timing (from ``reader``, the primary), the
    playable ``streams`` (stream_entry, primary codec first, rung 0 first), the poster."""
    if layout not in LAYOUTS:
        raise ManifestError(f"unknown layout {layout!r}: choose from {', '.join(LAYOUTS)}")
    h = reader.header
    fi = reader.frame_indices
    return {
        "format": MANIFEST_FORMAT, "manifest_version": MANIFEST_VERSION, "name": name, "layout": layout,
        "frames": len(reader), "first_frame": int(fi[0]), "last_frame": int(fi[-1]), "fps": h.fps,
        "duration_s": round(len(reader) / h.fps, 6) if h.fps > 0 else 0.0,
        "views": h.views, "tile_width": h.tile_width, "tile_height": h.tile_height, "gop": h.gop,
        "codecs": list(dict.fromkeys(s["codec"] for s in streams)),
        "rungs": len({s["rung"] for s in streams}),
        "poster": poster, "camera": camera, "streams": streams, "files": files or [],
    }


def check_manifest(m: dict) -> dict:
    """``m`` as a manifest of this version, or the ManifestError naming what is wrong (what
    the browser's reader checks too, web/transport/static_recording.js)."""
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"not a tele360 manifest (missing \"format\": \"{MANIFEST_FORMAT}\")")
    if m.get("manifest_version") != MANIFEST_VERSION:
        raise ManifestError(f"manifest version {m.get('manifest_version')!r}: this reader reads version {MANIFEST_VERSION}")
    for key in ("frames", "fps", "views", "tile_width", "tile_height", "streams", "layout"):
        if key not in m:
            raise ManifestError(f"the manifest has no {key!r}")
    if not m["streams"]:
        raise ManifestError("the manifest lists no streams")
    for s in m["streams"]:
        rows = s.get("keyframes") or []
        if not rows:
            raise ManifestError(f"stream {s.get('url')!r} has no keyframe table")
        if sum(r["frames"] for r in rows) != m["frames"]:
            raise ManifestError(f"stream {s.get('url')!r}: its keyframe table covers {sum(r['frames'] for r in rows)} "
                                f"frames, the manifest says {m['frames']}")
        ends = np.array([r["offset"] + r["length"] for r in rows])
        if rows[0]["offset"] != s["header"]["offset"] + s["header"]["length"] or \
                (np.array([r["offset"] for r in rows[1:]]) != ends[:-1]).any() or ends[-1] != s["bytes"]:
            raise ManifestError(f"stream {s.get('url')!r}: its GOPs do not tile the file's {s['bytes']} bytes")
    return m
