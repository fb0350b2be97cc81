"""Published recordings (``tele360 publish``, docs/PUBLISH.md) for the tests: a small real
recording of the tiny performer in HEVC and VP9 (the headless browser decodes only VP9, so a
player must choose it), and folders published from it."""
from __future__ import annotations

import json
from pathlib import Path

from viewer_py.cli import main as tele360_main


def encode_take(path: Path, frames: int = 90, gop: int = 10, codecs: str = "hevc,vp9", fps: float = 15.0,
                sound: bool = False) -> Path:
    """``frames`` frames of the tiny performer (2 views of 64x64), keyframes every ``gop``;
    ``sound``: with the demo's soundtrack (a click at each footfall, docs/AUDIO.md) in every
    rendition."""
    rc = tele360_main(["encode", f"synth:tiny:{frames}", "-o", str(path), "--codec", codecs, "--gop", str(gop),
                       "--fps", str(fps), "--no-progress"])
    assert rc == 0, f"tele360 encode exited {rc}"
    if sound:
        from viewer_py.codec.audio import add_audio
        from viewer_py.format.renditions import rendition_files
        from viewer_py.synth.soundtrack import soundtrack

        for f in rendition_files(path).values():
            add_audio(f, soundtrack(frames, fps))
    return path


def publish(rec: Path, out: Path, *args: str) -> dict:
    """``tele360 publish rec -o out ARGS``; the manifest it wrote."""
    rc = tele360_main(["publish", str(rec), "-o", str(out), *args])
    assert rc == 0, f"tele360 publish exited {rc}"
    return json.loads((out / "manifest.json").read_text())


def stream_of(manifest: dict, codec: str, rung=None) -> dict:
    return next(s for s in manifest["streams"] if s["codec"] == codec and s["rung"] == rung)


def gop_of(stream: dict, frame: int) -> dict:
    """The keyframe-table row of the GOP holding ``frame``."""
    return next(r for r in stream["keyframes"] if r["frame"] <= frame <= r["last_frame"])
