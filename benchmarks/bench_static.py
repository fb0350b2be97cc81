"""Playback of a published recording (tele360 publish, docs/PUBLISH.md) from nginx in
headless Chromium, for both layouts (byte ranges over one file, one file per GOP): time to
the first frame and per seek, against the bytes and the requests (round trips) each costs,
counted in nginx's access log; and the bytes fetched per second of playback against the
recording's bitrate (goal <= 1.1x). Over loopback and over shaped links (``--links``).

``loopback``: nginx on 127.0.0.1 and Chromium in this namespace. A round trip costs next to
nothing, so the times are this machine's (SwiftShader decode and draw dominate); the table
``over_links`` computes what a real link would add from the counted numbers (round trips x
RTT + bytes / rate: a model).

A netlab profile (``wifi``, ``lte``, ... tests/support/netlab.py): nginx listens on the
link's server_addr in this namespace and Chromium runs in the client namespace behind the
link (tc tbf for the rate, nftables for the loss, the delay line for the round trip; this
kernel has no netem). The same measurements, plus the browser's Resource Timing of each
data request (the network part of a time, beside the decode and draw), and beside each the
model's figure for that link, so the model is checked. Such a run makes namespaces and veths:
hold the netns lock (a new veth breaks every page another Chromium is loading):

    flock -x /tmp/netns.lock python benchmarks/bench_static.py [--links loopback,wifi,lte]
        [--layouts ranges,segments] [-o benchmarks/results/static.json] [--frames 180 --gop 15]

With ``-o`` an existing results file is updated: the links run replace theirs, the others
are kept (``--links wifi`` reruns wifi only).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.support import describe, log, machine, pct  # noqa: E402
from tests.support.browser import Browser, acquire_browser, chromium_path, release_browser, run_js  # noqa: E402
from tests.support.netlab import PROFILES, ShapedLink, check_available  # noqa: E402
from tests.support.published import encode_take, gop_of, publish, stream_of  # noqa: E402
from tests.support.static_hosts import Nginx, wait_quiet  # noqa: E402

LINKS = [("home 50 Mbit/s, 20 ms RTT", 50e6, 0.020), ("mobile 12 Mbit/s, 60 ms RTT", 12e6, 0.060),
         ("far 100 Mbit/s, 150 ms RTT", 100e6, 0.150)]

# Resource Timing of the data requests (the manifest and the .t360 files), ms after navigation
# start: what the network took, beside what the page did with it
JS_DATA_TIMING = """
(arg) => performance.getEntriesByType('resource')
  .filter(e => /manifest\\.json$|\\.t360$/.test(new URL(e.name).pathname) && e.startTime >= (arg || 0))
  .map(e => ({path: new URL(e.name).pathname, start: e.startTime, requestStart: e.requestStart,
              responseStart: e.responseStart, end: e.responseEnd, transfer: e.transferSize,
              connectMs: e.connectEnd - e.connectStart}))
"""

# Before the page's own scripts: a large Resource Timing buffer (the default 250 entries fill
# up over a run), and the first frame's time (performance.now(), polled every 2 ms: a raf
# poll from outside waits for SwiftShader's next frame)
INIT_PROBE = """
performance.setResourceTimingBufferSize(5000);
window.__static_bench = {firstFrameMs: null};
const __sb = setInterval(() => {
  const s = window.tele360 && window.tele360.state;
  if (s && s.framesShown >= 1) { window.__static_bench.firstFrameMs = performance.now(); clearInterval(__sb); }
}, 2);
"""

JS_SEEK = """
const t = window.tele360;
const t0 = performance.now();
const shown = t.waitForFrame(arg.frame, {timeoutMs: 60000});
await t.playback('seek', arg.frame);
const fetched = performance.now();
await shown;
return {t0, fetchedMs: fetched - t0, shownMs: performance.now() - t0};
"""


def rec_rows(rows, since=0.0):
    return [r for r in rows if r["uri"].endswith(".t360") and r["at"] >= since]


def run_layout(browser, host: Nginx, layout: str, manifest: dict, seeks: int, play_s: float) -> dict:
    vp9 = stream_of(manifest, "vp9")
    page = browser.new_page(viewport=(320, 240))
    page.add_init_script(INIT_PROBE)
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
        first["page"] = first_frame_timing(page, layout)
        # seeks (paused: nothing is fetched ahead), to random frames
        rng = random.Random(1)
        seek_rows = []
        wait_quiet(host)
        for f in rng.sample(range(manifest["frames"]), seeks):
            since = time.time()
            t = run_js(page, JS_SEEK, {"frame": f})
            got = rec_rows(wait_quiet(host), since)
            gop = gop_of(vp9, f)
            timing = page.evaluate(JS_DATA_TIMING, t["t0"])
            seek_rows.append({"frame": f, "ms": round(t["shownMs"]), "fetch_ms": round(t["fetchedMs"]),
                              "requests": len(got), "bytes": sum(r["sent"] for r in got), "gop_bytes": gop["length"],
                              "frames_decoded": f - gop["frame"] + 1,
                              # the request's own time, from the browser (0 when the GOP was held)
                              "network_ms": round(max((e["end"] for e in timing), default=0) - min((e["start"] for e in timing), default=0)),
                              "connect_ms": round(sum(e["connectMs"] for e in timing))})
        # steady playback at rate 1 from the start. The window starts in the middle of the third
        # GOP: the fetches of the start are behind it, and a GOP boundary (where the player asks
        # for the GOP 2 ahead) is half a GOP away from each end of it, so a fetch that takes
        # less than half a GOP falls in or out of the window whole (a window starting on a
        # boundary counts one GOP more or less over a slower link)
        t_play = time.time()
        # (frame 0 on screen first: the shown frame is still the last seek's until then, which
        # may be past start_at already)
        run_js(page, "const t = window.tele360; const shown = t.waitForFrame(0, {timeoutMs: 60000}); "
                     "await t.playback('seek', 0); await shown; await t.playback('play');")
        start_at = 2 * manifest["gop"] + manifest["gop"] // 2
        page.wait_for_function(f"() => window.tele360.state.frameIndex >= {start_at}", timeout=60000)
        f0, since = page.evaluate("() => window.tele360.state.playback.frame_index"), time.time()
        page.wait_for_timeout(play_s * 1000)  # (the playback window measured)
        f1, until = page.evaluate("() => window.tele360.state.playback.frame_index"), time.time()
        run_js(page, "await window.tele360.playback('pause');")
        all_rows = wait_quiet(host)
        got = [r for r in rec_rows(all_rows, since) if r["at"] <= until]
        before = [r for r in rec_rows(all_rows, t_play) if r["at"] < since]
        frames = (f1 - f0) % manifest["frames"]
        media_s = frames / manifest["fps"]
        fetched_bps = sum(r["sent"] for r in got) * 8 / media_s
        play = {"wall_s": round(until - since, 2), "frames_advanced": frames, "media_s": round(media_s, 2),
                "fps_played": round(frames / (until - since), 2), "requests": len(got),
                "fetched_bps": round(fetched_bps), "bitrate_bps": vp9["bitrate_bps"],
                "ratio": round(fetched_bps / vp9["bitrate_bps"], 3),
                # [s after the window's start (nginx's log time: the answer's end), Range, bytes sent]
                "fetches": [[round(r["at"] - since, 2), r["range"] or r["uri"], r["sent"]] for r in got],
                "fetches_before": [[round(r["at"] - since, 2), r["range"] or r["uri"], r["sent"]] for r in before]}
        fetched = [s for s in seek_rows if s["requests"]]
        return {"first_frame": first, "seeks": seek_rows, "playback": play,
                "seek_ms_p50": pct([s["ms"] for s in seek_rows], 50),
                "seek_ms_p95": pct([s["ms"] for s in seek_rows], 95),
                # the seeks that fetched (a GOP still held costs no request)
                "seek_fetched_ms_p50": pct([s["ms"] for s in fetched], 50),
                "seek_fetched_ms_p95": pct([s["ms"] for s in fetched], 95),
                "seek_network_ms_p50": pct([s["network_ms"] for s in fetched], 50),
                "seek_network_ms_p95": pct([s["network_ms"] for s in fetched], 95),
                "seek_bytes_over_gop_max": round(max(s["bytes"] / s["gop_bytes"] for s in seek_rows), 3),
                "seek_requests": sorted({s["requests"] for s in seek_rows})}
    finally:
        page.context.close()
        browser.contexts.remove(page.context)


def first_frame_timing(page, layout: str) -> dict:
    """The first frame's time in the page (ms after navigation start), split: until the
    manifest is asked for (the page, its modules, WebGPU), the data it waits for (the
    manifest, then the header and the first GOP: the network), and after (decode and draw)."""
    page.wait_for_function("() => window.__static_bench && window.__static_bench.firstFrameMs !== null", timeout=30000)
    first_ms = page.evaluate("() => window.__static_bench.firstFrameMs")
    entries = page.evaluate(JS_DATA_TIMING, 0)
    man = next(e for e in entries if e["path"].endswith("manifest.json"))
    recs = [e for e in entries if e["path"].endswith(".t360") and e["start"] >= man["end"]][:1 if layout == "ranges" else 2]
    data_end = max(e["end"] for e in recs)
    return {"first_frame_ms": round(first_ms), "manifest_start_ms": round(man["start"]),
            # a new TCP connection's handshake (0: a kept-alive one), per request
            "connect_ms": [round(e["connectMs"]) for e in [man] + recs],
            "first_byte_ms": [round(e["responseStart"] - e["start"]) for e in [man] + recs],
            # from asking for the manifest to the first GOP's last byte (the manifest's check and
            # the codec's choice, WebCodecs isConfigSupported, come between the two requests)
            "data_ms": round(data_end - man["start"]), "manifest_ms": round(man["end"] - man["start"]),
            "gop_ms": round(data_end - min(e["start"] for e in recs)),
            "after_data_ms": round(first_ms - data_end)}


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


def slow_start_rounds(nbytes: int, mss: int = 1448, initial: int = 10) -> int:
    """Round trips past the first that TCP's slow start takes to send ``nbytes`` from its
    initial window (doubling each round; a rate limit may make it more)."""
    segs, sent, cwnd, rounds = -(-nbytes // mss), 0, initial, 0
    while sent + cwnd < segs:
        sent, cwnd, rounds = sent + cwnd, cwnd * 2, rounds + 1
    return rounds


def model_for(profile, r: dict) -> dict:
    """The model's figures for one link and one layout's measured run, beside what was
    measured: round trips x RTT + bytes / rate, from the bytes nginx sent on this link (HTTP
    bytes: TCP/IP headers, ~3.6 % on top, slow start and the loss's retransmissions are not
    in it)."""
    rtt, rate = profile.rtt_ms / 1000, profile.down_mbit * 1e6
    ff = r["first_frame"]
    fetched = [s for s in r["seeks"] if s["requests"]]
    seek = [1000 * (s["requests"] * rtt + s["bytes"] * 8 / rate) for s in fetched]
    # a seek's request on a connection whose window is back at 10 segments (Linux restarts
    # slow start after an idle RTO, and a seek may take any of the browser's 6 connections)
    seek_tcp = [1000 * (rtt * (1 + slow_start_rounds(s["bytes"])) + s["bytes"] * 8 / rate) for s in fetched]
    # the same with TCP's costs: a round trip per new connection the request opened (the
    # browser's connectStart..End) and slow start from the initial window of 10 segments
    # (the first frame's connections are new or carried only small modules)
    crit_rows = [ff["critical_bytes"] - ff["first_gop_bytes"], ff["first_gop_bytes"]]  # manifest (+ header), GOP 0
    conns = [1 if c > 0 else 0 for c in ff["page"]["connect_ms"]]
    conns = [conns[0], max(conns[1:])]
    tcp = sum(rtt * (1 + c + slow_start_rounds(b)) + b * 8 / rate for b, c in zip(crit_rows, conns))
    return {"first_frame_data_ms": round(1000 * (ff["critical_round_trips"] * rtt + ff["critical_bytes"] * 8 / rate)),
            "first_frame_data_ms_tcp": round(1000 * tcp),
            # the two requests' own times (data_ms adds the page's work between them)
            "first_frame_data_ms_measured": ff["page"]["manifest_ms"] + ff["page"]["gop_ms"],
            "seek_network_ms_p50": pct(seek, 50), "seek_network_ms_p95": pct(seek, 95),
            "seek_network_ms_p50_tcp_cold": pct(seek_tcp, 50),
            "seek_network_ms_p50_measured": r["seek_network_ms_p50"],
            "seek_network_ms_p95_measured": r["seek_network_ms_p95"]}


def run_link(name: str, root: Path, manifests: dict, args) -> dict:
    """The layouts over one shaped link: nginx on its server_addr here, Chromium behind it."""
    chromium = chromium_path()
    if chromium is None:
        raise SystemExit("no chromium on PATH (apt-get install chromium)")
    profile = PROFILES[name]
    res = {"profile": {"down_mbit": profile.down_mbit, "up_mbit": profile.up_mbit, "rtt_ms": profile.rtt_ms,
                       "down_loss": profile.down_loss, "up_loss": profile.up_loss, "queue_ms": profile.queue_ms},
           "load_start": [round(x, 2) for x in os.getloadavg()], "layouts": {}, "model": {}}
    with tempfile.TemporaryDirectory(prefix="bench_static_link_") as tmp, ShapedLink(name) as link:
        host = Nginx(root, bind=link.server_addr)
        wrapper = link.write_client_wrapper(Path(tmp) / "chromium-in-client", chromium)
        browser = None
        try:
            # the link's address is not a secure context (WebGPU needs one): treated as one
            browser = Browser(str(wrapper), extra_flags=[f"--unsafely-treat-insecure-origin-as-secure={host.url}"])
            for lay in args.layouts:
                log(f"link {name}, layout {lay}")
                r = res["layouts"][lay] = run_layout(browser, host, lay, manifests[lay], args.seeks, args.play_s)
                res["model"][lay] = model_for(profile, r)
                log(json.dumps({k: v for k, v in r.items() if k != "seeks"}))
                log("model", json.dumps(res["model"][lay]))
            res["link_stats"] = link.stats()
        finally:
            if browser is not None:
                browser.close()
            host.close()
    res["load_end"] = [round(x, 2) for x in os.getloadavg()]
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=None, help="JSON results file (updated: links not run are kept)")
    ap.add_argument("--links", default="loopback,wifi,lte",
                    help=f"loopback (nginx on 127.0.0.1, nothing shaped) and/or netlab profiles ({', '.join(p for p in PROFILES if p != 'loopback')})")
    ap.add_argument("--layouts", default="ranges,segments", help="ranges and/or segments, in that order")
    ap.add_argument("--frames", type=int, default=180)
    ap.add_argument("--gop", type=int, default=15)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--seeks", type=int, default=16)
    ap.add_argument("--play-s", type=float, default=10.0)
    ap.add_argument("--remodel", type=Path, metavar="JSON",
                    help="recompute the model's figures of a results file's links from its measured runs, and exit")
    args = ap.parse_args()
    if args.remodel:
        out = json.loads(args.remodel.read_text())
        for name, res in out.get("links", {}).items():
            res["model"] = {lay: model_for(PROFILES[name], r) for lay, r in res["layouts"].items()}
        args.remodel.write_text(json.dumps(out, indent=1) + "\n")
        print(json.dumps({n: r["model"] for n, r in out.get("links", {}).items()}, indent=1))
        return 0
    links = [x.strip() for x in args.links.split(",") if x.strip()]
    args.layouts = [x.strip() for x in args.layouts.split(",") if x.strip()]
    bad = [x for x in links if x not in PROFILES or PROFILES[x].schedule]
    if bad or not links:
        ap.error(f"--links {args.links}: choose from {', '.join(p for p in PROFILES if not PROFILES[p].schedule)}")
    if not args.layouts or not set(args.layouts) <= {"ranges", "segments"}:
        ap.error(f"--layouts {','.join(args.layouts)}: ranges and/or segments")
    shaped = [x for x in links if x != "loopback"]
    if shaped:
        check_available()
    out = json.loads(Path(args.output).read_text()) if args.output and Path(args.output).exists() else {}
    result, per_link = {}, {}
    with tempfile.TemporaryDirectory(prefix="bench_static_") as d:
        root = Path(d)
        # readable by nginx's workers and Chromium whoever they run as
        root.chmod(0o755)
        log(f"encoding {args.frames} frames of the tiny performer (HEVC + VP9, GOP {args.gop})")
        take = encode_take(root / "take.t360", frames=args.frames, gop=args.gop, fps=args.fps)
        manifests = {lay: publish(take, root / lay, "--layout", lay) for lay in ("ranges", "segments")}
        files = {lay: sum(1 for p in (root / lay).rglob("*") if p.is_file() and "player" not in p.parts)
                 for lay in manifests}
        if "loopback" in links:
            load_start = [round(x, 2) for x in os.getloadavg()]
            host = Nginx(root)
            browser = acquire_browser()
            try:
                for lay in args.layouts:
                    log(f"loopback, layout {lay}")
                    result[lay] = run_layout(browser, host, lay, manifests[lay], args.seeks, args.play_s)
                    log(json.dumps({k: v for k, v in result[lay].items() if k != "seeks"}))
            finally:
                release_browser(browser)
                host.close()
            load_end = [round(x, 2) for x in os.getloadavg()]
        for name in shaped:
            per_link[name] = run_link(name, root, manifests, args)
    vp9 = stream_of(manifests["ranges"], "vp9")
    out.update({"bench": "static", "describe": describe(),
                "recording": {"profile": "tiny", "frames": args.frames, "gop": args.gop,
                              "fps": args.fps, "vp9_bytes": vp9["bytes"], "vp9_bitrate_bps": vp9["bitrate_bps"],
                              "gop_bytes_mean": round(sum(r["length"] for r in vp9["keyframes"]) / len(vp9["keyframes"]))},
                "files_to_upload": files})
    if result:
        out.update({"machine": machine(note="nginx; loopback (round trips counted) and the links under links (shaped)",
                                       load_start=load_start, load_end=load_end),
                    "layouts": result, "over_links": over_links(result, manifests["ranges"])})
    if per_link:
        out.setdefault("links", {}).update(per_link)
        out["links_note"] = ("nginx on the link's server_addr, Chromium in the client namespace behind a netlab "
                             "ShapedLink (tc tbf rate, nftables loss, delay-line round trip); load = os.getloadavg()")
    text = json.dumps(out, indent=1)
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
