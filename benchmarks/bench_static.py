"""Playback of a published recording (tele360 publish, docs/PUBLISH.md) from nginx on
loopback in headless Chromium, for both layouts (byte ranges over one file, one file per
GOP): time to the first frame and per seek, against the bytes and the requests (round trips)
each costs, counted in nginx's access log; and the bytes fetched per second of playback
against the recording's bitrate (goal <= 1.1x).

On loopback a round trip costs next to nothing, so the times here are this machine's
(SwiftShader decode and draw dominate); what a real link adds is its round-trip time per
counted round trip plus the bytes over its rate: the table `over_links` computes that from
the counted numbers (a model, not a measurement: no network namespace is used, so the run
needs no netns lock).

    python benchmarks/bench_static.py [-o benchmarks/results/static.json] [--frames 180 --gop 15]
"""
from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.support import describe, log, machine, pct  # noqa: E402
from tests.support.browser import acquire_browser, release_browser, run_js  # noqa: E402
from tests.support.published import encode_take, gop_of, publish, stream_of  # noqa: E402
from tests.support.static_hosts import Nginx, wait_quiet  # noqa: E402

LINKS = [("home 50 Mbit/s, 20 ms RTT", 50e6, 0.020), ("mobile 12 Mbit/s, 60 ms RTT", 12e6, 0.060),
         ("far 100 Mbit/s, 150 ms RTT", 100e6, 0.150)]

JS_SEEK = """
const t = window.tele360;
const t0 = performance.now();
const shown = t.waitForFrame(arg.frame, {timeoutMs: 60000});
await t.playback('seek', arg.frame);
const fetched = performance.now();
await shown;
return {fetchedMs: fetched - t0, shownMs: performance.now() - t0};
"""


def rec_rows(rows, since=0.0):
    return [r for r in rows if r["uri"].endswith(".t360") and r["at"] >= since]


def run_layout(browser, host: Nginx, layout: str, manifest: dict, seeks: int, play_s: float) -> dict:
    vp9 = stream_of(manifest, "vp9")
    page = browser.new_page(viewport=(320, 240))
    try:
        n0 = len(host.access())
        t_nav = time.time()
        page.goto(f"{host.url}/{layout}/index.html")
        page.wait_for_function("() => window.tele360?.state && (window.tele360.state.framesShown >= 1 || window.tele360.state.message)",
                               timeout=180000, polling="raf")
        t_first = time.time()
        assert not page.evaluate("() => window.tele360.state.message"), page.evaluate("() => window.tele360.state.message")
        run_js(page, "await window.tele360.playback('pause');")
        rows = host.access()[n0:]
        data_rows = [r for r in rows if r["at"] <= t_first and (r["uri"].endswith(".t360") or r["uri"].endswith("manifest.json"))]
        # what the first frame waits for: the manifest, then the header and the first GOP (one
        # Range request; two parallel ones in the segments layout); the rest is prefetch
        crit = [r for r in data_rows if r["uri"].endswith("manifest.json")][:1] + \
            [r for r in data_rows if r["uri"].endswith(".t360")][:1 if layout == "ranges" else 2]
        first = {"ms": round((t_first - t_nav) * 1000), "data_requests": len(data_rows),
                 "data_bytes": sum(r["sent"] for r in data_rows), "critical_round_trips": 2,
                 "critical_requests": len(crit), "critical_bytes": sum(r["sent"] for r in crit),
                 "first_gop_bytes": vp9["keyframes"][0]["length"], "all_requests": len([r for r in rows if r["at"] <= t_first])}
        # seeks (paused: nothing is fetched ahead), to random frames
        rng = random.Random(1)
        seek_rows = []
        wait_quiet(host)
        for f in rng.sample(range(manifest["frames"]), seeks):
            since = time.time()
            t = run_js(page, JS_SEEK, {"frame": f})
            got = rec_rows(wait_quiet(host), since)
            gop = gop_of(vp9, f)
            seek_rows.append({"frame": f, "ms": round(t["shownMs"]), "fetch_ms": round(t["fetchedMs"]),
                              "requests": len(got), "bytes": sum(r["sent"] for r in got), "gop_bytes": gop["length"],
                              "frames_decoded": f - gop["frame"] + 1})
        # steady playback at rate 1 from the start (the window starts after one GOP of play)
        run_js(page, "await window.tele360.playback('seek', 0); await window.tele360.playback('play');")
        page.wait_for_function(f"() => window.tele360.state.frameIndex >= {manifest['gop']}", timeout=60000)
        f0, since = page.evaluate("() => window.tele360.state.playback.frame_index"), time.time()
        page.wait_for_timeout(play_s * 1000)  # (the playback window measured)
        f1, until = page.evaluate("() => window.tele360.state.playback.frame_index"), time.time()
        run_js(page, "await window.tele360.playback('pause');")
        got = [r for r in rec_rows(wait_quiet(host), since) if r["at"] <= until]
        frames = (f1 - f0) % manifest["frames"]
        media_s = frames / manifest["fps"]
        fetched_bps = sum(r["sent"] for r in got) * 8 / media_s
        play = {"wall_s": round(until - since, 2), "frames_advanced": frames, "media_s": round(media_s, 2),
                "fps_played": round(frames / (until - since), 2), "requests": len(got),
                "fetched_bps": round(fetched_bps), "bitrate_bps": vp9["bitrate_bps"],
                "ratio": round(fetched_bps / vp9["bitrate_bps"], 3)}
        return {"first_frame": first, "seeks": seek_rows, "playback": play,
                "seek_ms_p50": pct([s["ms"] for s in seek_rows], 50),
                "seek_bytes_over_gop_max": round(max(s["bytes"] / s["gop_bytes"] for s in seek_rows), 3),
                "seek_requests": sorted({s["requests"] for s in seek_rows})}
    finally:
        page.context.close()
        browser.contexts.remove(page.context)


def over_links(result: dict, manifest: dict) -> list[dict]:
    """Time to the first frame and per seek over real links, from the counted round trips and
    bytes (a model: round trips x RTT + bytes / rate; the decode/draw time of a real GPU is
    left out)."""
    out = []
    for name, rate, rtt in LINKS:
        for layout, r in result.items():
            ff = r["first_frame"]
            # the page and its modules come first (cached by a CDN and the browser after the first visit)
            first = ff["critical_round_trips"] * rtt + ff["critical_bytes"] * 8 / rate  # manifest, then header + GOP 0
            seek = [s["requests"] * rtt + s["bytes"] * 8 / rate for s in r["seeks"]]
            out.append({"link": name, "layout": layout, "first_frame_data_ms": round(first * 1000),
                        "seek_ms_p50": pct([1000 * x for x in seek], 50)})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=None, help="JSON results file")
    ap.add_argument("--frames", type=int, default=180)
    ap.add_argument("--gop", type=int, default=15)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--seeks", type=int, default=8)
    ap.add_argument("--play-s", type=float, default=10.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_static_") as d:
        root = Path(d)
        log(f"encoding {args.frames} frames of the tiny performer (HEVC + VP9, GOP {args.gop})")
        take = encode_take(root / "take.t360", frames=args.frames, gop=args.gop, fps=args.fps)
        manifests = {lay: publish(take, root / lay, "--layout", lay) for lay in ("ranges", "segments")}
        files = {lay: sum(1 for p in (root / lay).rglob("*") if p.is_file() and "player" not in p.parts)
                 for lay in manifests}
        host = Nginx(root)
        browser = acquire_browser()
        try:
            result = {}
            for lay, m in manifests.items():
                log(f"layout {lay}")
                result[lay] = run_layout(browser, host, lay, m, args.seeks, args.play_s)
                log(json.dumps({k: v for k, v in result[lay].items() if k != "seeks"}))
        finally:
            release_browser(browser)
            host.close()
    vp9 = stream_of(manifests["ranges"], "vp9")
    out = {"bench": "static", "machine": machine(note="loopback nginx; round trips counted, not shaped"),
           "describe": describe(), "recording": {"profile": "tiny", "frames": args.frames, "gop": args.gop,
                                                 "fps": args.fps, "vp9_bytes": vp9["bytes"],
                                                 "vp9_bitrate_bps": vp9["bitrate_bps"],
                                                 "gop_bytes_mean": round(sum(r["length"] for r in vp9["keyframes"]) / len(vp9["keyframes"]))},
           "files_to_upload": files, "layouts": result, "over_links": over_links(result, manifests["ranges"])}
    text = json.dumps(out, indent=1)
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
