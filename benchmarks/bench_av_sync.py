"""A/V sync of the demo, measured (docs/AUDIO.md "Measured").

The demo performer's soundtrack clicks at each footfall (viewer_py/synth/soundtrack.py: a
foot lands every 0.6 s, on frame 18 k at 30 fps). Three measurements:

1. **Browser** (headless Chromium, ``--autoplay-policy=no-user-gesture-required``): the page
   finds the clicks in the sound it decoded (WebCodecs AudioDecoder) and notes when each is
   heard (its scheduled context time through ``AudioContext.getOutputTimestamp`` to
   performance.now()); the render loop notes when each frame was presented. Offset of an
   event = presentation of the frame captured with the click minus the click heard
   (> 0: the sound came first). Then a forced picture skip (the decoder waits for the next
   keyframe, ``decoder.gap``) and the largest hole in the scheduled sound around it.
2. **Python live client** (``viewer_py.transport.live``): the clicks in the sound it decoded
   (PyAV Opus) against the capture (send) timestamps of the frames it received.
3. **Python MP4** (``tele360 render`` of the demo recording): the clicks decoded from the MP4's
   Opus track against the presentation times of the footfall frames in its H.264 track.

Plus the audio bit rate on the wire (records included) of the demo recording.

    python benchmarks/bench_av_sync.py [--seconds 60] [--json out.json]

The picture side in headless Chromium here runs on SwiftShader (WebGPU on the CPU), on a
2-core VM: the tiny profile (2 views of 64x64) keeps it within a frame period.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks.support import describe, log, machine, start_server  # noqa: E402

FLAGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-quic", "--enable-unsafe-webgpu", "--autoplay-policy=no-user-gesture-required"]
WINDOW_EARLY_MS, WINDOW_LATE_MS = 45.0, -125.0  # ITU-R BT.1359: sound early / sound late
WARMUP_S = 5.0


def summary(offsets_ms) -> dict:
    a = np.asarray(offsets_ms, float)
    if not len(a):
        return {"events": 0}
    return {"events": int(len(a)), "mean_ms": round(float(a.mean()), 1), "min_ms": round(float(a.min()), 1),
            "max_ms": round(float(a.max()), 1), "p50_ms": round(float(np.median(a)), 1),
            "within_window": bool(((a <= WINDOW_EARLY_MS) & (a >= WINDOW_LATE_MS)).all()),
            "mean_within_20ms": bool(abs(a.mean()) <= 20.0)}


def pair_events(events, presented, fps: float = 30.0):
    """Offsets (ms) of the clicks heard against the frames captured with them."""
    out = []
    frames = [p for p in presented if p["captureTs"] is not None]
    for e in events:
        best = min(frames, key=lambda p: abs(p["captureTs"] - e["captureTs"]), default=None)
        if best is None or abs(best["captureTs"] - e["captureTs"]) > 0.5 / fps:
            continue  # the frame of that footfall was not shown (dropped): no pair
        out.append(best["presentedAt"] - e["outAt"])
    return out


def browser_run(base: str, seconds: float, skip: bool = True) -> dict:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=shutil.which("chromium"), args=FLAGS)
        try:
            page = b.new_page(viewport={"width": 640, "height": 480})
            page.goto(f"{base}/view/demo")
            page.wait_for_function("() => window.tele360?.audio && window.tele360.audio.stats().running "
                                   "&& window.tele360.state.framesShown > 5", timeout=180_000)
            support = page.evaluate("async () => (await AudioDecoder.isConfigSupported("
                                    "{codec: 'opus', sampleRate: 48000, numberOfChannels: 1})).supported")
            # warm-up: the sound learns how late the picture comes (audio.js retard) in the first
            # seconds; events count from WARMUP_S after the sound started
            page.wait_for_function("() => window.tele360.audio.events().length >= 1", timeout=60_000)
            start_at = page.evaluate("() => window.tele360.audio.events()[0].outAt") + WARMUP_S * 1000
            t0 = time.monotonic()
            n_events = int((seconds + WARMUP_S) / 0.6) + 1
            page.wait_for_function(f"() => window.tele360.audio.events().length >= {n_events}",
                                   timeout=int((seconds * 3 + 60) * 1000))
            sync_s = time.monotonic() - t0
            events = [e for e in page.evaluate("() => window.tele360.audio.events()") if e["outAt"] >= start_at]
            presented = page.evaluate("() => window.tele360.audio.presented()")
            before = page.evaluate("() => window.tele360.audio.stats()")
            offsets = pair_events(events, presented)
            result = {"decoder_supports_opus": support, "seconds": round(sync_s, 1), "warmup_s": WARMUP_S,
                      "offsets": summary(offsets), "offsets_ms": [round(o, 1) for o in offsets],
                      "frames_presented": len(presented), "audio": {k: v for k, v in before.items() if k != "gapLog"},
                      "hud": page.evaluate("() => document.getElementById('tele360-status').textContent")}
            if skip:
                # a forced picture skip: the decoder drops what it holds and waits for a keyframe
                shown = page.evaluate("() => window.tele360.state.framesShown")
                skip_at = page.evaluate("() => performance.now()")
                page.evaluate("() => window.tele360.app.session.decoder.gap('benchmark: forced keyframe wait')")
                page.wait_for_function(f"() => window.tele360.state.framesShown > {shown} + 45", timeout=120_000)
                after = page.evaluate("() => window.tele360.audio.stats()")
                during = [g for g in after["gapLog"] if g["at"] >= skip_at]
                result["skip"] = {"gaps_before": before["gaps"], "gaps_after": after["gaps"],
                                  "max_gap_ms": round(max((g["ms"] for g in during), default=0.0), 2),
                                  "holes_during": during, "missing_packets": after["missing"],
                                  "late_packets": after["late"] - before["late"],
                                  "anchors": after["anchors"] - before["anchors"],
                                  "picture_gaps": page.evaluate("() => window.tele360.state.gaps")}
            return result
        finally:
            b.close()


def live_client_run(base: str, seconds: float) -> dict:
    from viewer_py.synth.soundtrack import click_onsets
    from viewer_py.transport.live import open_live

    ws = base.replace("http://", "ws://") + "/ws/demo?codec=vp9"
    with open_live(ws, timeout=30) as live:
        frames = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            f = live.next_frame(30)
            frames.append((f.frame_index, f.record.timestamp))
        t0, t1 = frames[0][1], frames[-1][1]
        tl = live.audio(t0, t1 - t0)
    ts = np.array([t for _, t in frames])
    onsets = click_onsets(tl.pcm) / 48000 + tl.start
    offsets = []
    for o in onsets[1:]:
        k = int(np.argmin(np.abs(ts - o)))
        if abs(ts[k] - o) < 0.5 / 30:
            offsets.append((ts[k] - o) * 1000)  # the frame's (send) time minus the click's, as stamped
    return {"frames": len(frames), "offsets": summary(offsets)}


def mp4_run(recording: Path, seconds: float, tmp: Path) -> dict:
    import av

    from viewer_py.synth.soundtrack import click_onsets

    out = tmp / "render.mp4"
    loops = max(1, int(round(seconds / 3.0)))
    r = subprocess.run([sys.executable, "-m", "tele360", "render", str(recording), "-o", str(out), "--size", "64x64",
                        "--loop-count", str(loops), "--no-progress"], cwd=ROOT, capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"tele360 render failed ({r.returncode}): {r.stderr}")
    probe = json.loads(subprocess.run(["ffprobe", "-v", "error", "-show_entries",
                                       "stream=codec_type,codec_name,start_time,duration", "-of", "json", str(out)],
                                      capture_output=True, text=True, check=True).stdout)
    streams = {s["codec_type"]: s for s in probe["streams"]}
    with av.open(str(out)) as c:
        vts = np.array([float(f.pts * f.time_base) for f in c.decode(c.streams.video[0])])
    with av.open(str(out)) as c:
        pcm = np.concatenate([f.to_ndarray().reshape(-1) for f in c.decode(c.streams.audio[0])])
    onsets = click_onsets(pcm) / 48000
    # footfall frames of each loop: 0, 18, 36, 54, 72 of every 90
    frames = [k * 90 + f for k in range(loops) for f in (0, 18, 36, 54, 72)]
    n = min(len(onsets), len(frames))
    offsets = (vts[frames[:n]] - onsets[:n]) * 1000
    return {"ffprobe": streams, "events": int(len(onsets)), "offsets": summary(offsets)}


def audio_rate(recording: Path) -> dict:
    from viewer_py.format.recording import RecordingReader

    with RecordingReader(recording) as r:
        recs = list(r.iter_audio())
        secs = len(r) / r.header.fps
    wire = sum(len(a.to_bytes()) for a in recs)
    opus = sum(len(a.packet) for a in recs)
    return {"packets": len(recs), "opus_kbit_s": round(8 * opus / secs / 1000, 1),
            "wire_kbit_s": round(8 * wire / secs / 1000, 1), "within_64": 8 * wire / secs <= 64000}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--skip-browser", action="store_true")
    ap.add_argument("--skip-python", action="store_true", help="only the browser measurement")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log("starting tele360 serve (tiny demo, vp9 for the browser)")
        proc, base = start_server("--demo-profile", "tiny", "--demo-codec", "hevc,vp9", "--data-dir", str(tmp),
                                  "--no-progress")
        try:
            from tests.support.waiting import wait_for
            from benchmarks.support import http_json

            def demo_playing():
                try:
                    return (http_json(f"{base}/api/streams/demo/stats") or {}).get("frames_in", 0) > 0
                except OSError:  # 503 while the demo is encoded
                    return False

            wait_for(demo_playing, timeout=300, what="the demo", interval=0.5)
            # a copy of the demo's primary recording (the one-rung file served first is deleted
            # once the ladder is ready)
            src = max((p for p in tmp.rglob("demo-*.t360") if not p.name.endswith(".vp9.t360")), key=lambda p: len(p.name))
            rec = tmp / "demo_copy.t360"
            shutil.copy(src, rec)
            res = {"machine": machine(), "describe": describe(), "seconds": args.seconds,
                   "audio_rate": audio_rate(rec)}
            log("audio rate", res["audio_rate"])
            if not args.skip_browser:
                log(f"browser: {args.seconds:g} s of the demo in headless Chromium")
                res["browser"] = browser_run(base, args.seconds)
                log("browser", res["browser"]["offsets"], res["browser"].get("skip"))
            if not args.skip_python:
                log(f"Python live client: {args.seconds:g} s")
                res["live_client"] = live_client_run(base, args.seconds)
                log("live client", res["live_client"]["offsets"])
                log("Python render MP4")
                res["mp4"] = mp4_run(rec, args.seconds, tmp)
                log("mp4", res["mp4"]["offsets"])
        finally:
            proc.terminate()
            proc.wait(30)
    text = json.dumps(res, indent=2, default=str)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
