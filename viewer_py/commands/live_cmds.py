"""``tele360 watch``: watch a live stream and print, once a second, what its viewer sees:
frames per second, glass-to-glass latency, how far behind live, the ladder rung
(viewer_py/transport/live_stats.py; docs/VIEWER.md "Watching a live stream")."""
from __future__ import annotations

import json
import sys
import time

from ..cli import UsageError
from .format_cmds import add_rung_argument

PRINT_INTERVAL_S = 1.0


def register(sub) -> None:
    p = sub.add_parser(
        "watch", help="watch a live stream: fps, glass-to-glass latency, behind, rung, once a second",
        description="Connect to a live stream as a viewer (decoding every frame, sending the server the "
                    "viewer report every second, as the browser does) and print its figures once a second: "
                    "frames per second, glass-to-glass latency (capture timestamp -> decoded) p50 and p95 over "
                    "the last 5 s, how long ago the newest frame was captured (behind), the bitrate-ladder rung "
                    "and its switches, frames late (over 500 ms) and dropped.")
    p.add_argument("source", metavar="URL", help="live stream URL (ws://HOST:PORT/ws/STREAM, webrtc+http://HOST:PORT/STREAM)")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to watch (default 10; 0: until Ctrl-C)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--decoded", action="store_true", help="let the server decode (?decoded=1)")
    p.add_argument("--json", action="store_true", help="one JSON object a line instead of text")
    p.add_argument("--timeout", type=float, default=30.0, help="give up when no frame arrives for this many seconds (default 30)")
    p.add_argument("--latency-budget-ms", type=float, default=300.0, metavar="MS",
                   help="at most this much media time waits for the decoder; past it the viewer skips to the "
                        "newest keyframe, as the server does (default 300, the server's; 0: no time budget)")
    add_rung_argument(p)
    p.set_defaults(handler=cmd_watch)


def rung_text(rung: int | None, rungs: int | None) -> str:
    """"rung R of N" numbered as ?rung= and the server number rungs (0 is the best), as the
    browser's HUD says it (web/app/overlay.js rungText); "no ladder" without one."""
    if rung is None or not rungs:
        return "no ladder"
    return f"rung {rung} of {rungs}" + (" (best)" if rung == 0 else " (lowest)" if rung == rungs - 1 else "")


def timing_line(t) -> str:
    """One frame's figures (a LiveTiming)."""
    return f"latency {t.latency_ms:.0f} ms (capture -> decoded), behind {t.behind_ms:.0f} ms, {rung_text(t.rung, t.rungs)}"


def stats_line(s: dict, elapsed: float) -> str:
    """LiveStats.snapshot() as one line."""
    ms = lambda v: "–" if v is None else f"{v:.0f} ms"  # noqa: E731
    return (f"{elapsed:5.1f} s: {s['frames']} frames · {s['fps']:.1f} fps · latency {ms(s['latency_ms'])} "
            f"(p95 {ms(s['latency_p95_ms'])}) · behind {ms(s['behind_ms'])} · {rung_text(s['rung'], s['rungs'])} · "
            f"{s['rung_switches']} rung switches · {s['late']} late · {s['dropped']} dropped")


def cmd_watch(args) -> int:
    from ..transport.live import open_live

    if "://" not in args.source:
        raise UsageError(f"{args.source}: watch takes a live stream URL (ws://HOST:PORT/ws/STREAM)")
    if args.seconds < 0 or (args.frames is not None and args.frames < 1) or args.timeout <= 0:
        raise UsageError("--seconds must be >= 0, --frames >= 1 and --timeout > 0")
    if not 0 <= args.latency_budget_ms <= 60000:
        raise UsageError(f"--latency-budget-ms {args.latency_budget_ms:g}: must be 0..60000 (0: no time budget)")
    with open_live(args.source, rung=args.rung, decoded=True if args.decoded else None,
                   timeout=min(args.timeout, 15.0), latency_budget_ms=args.latency_budget_ms) as live:
        t0 = time.monotonic()
        end = t0 + args.seconds if args.seconds else None
        next_print = t0 + PRINT_INTERVAL_S
        last_frame = t0
        frames = 0
        while True:
            now = time.monotonic()
            if (end is not None and now >= end) or (args.frames is not None and frames >= args.frames):
                break
            if now - last_frame > args.timeout:
                raise TimeoutError(f"{args.source}: no frame for {args.timeout:g} s")
            wait = max(0.01, min(next_print, end or next_print) - now)
            try:
                live.next_frame(wait)
                frames += 1
                last_frame = time.monotonic()
            except TimeoutError:
                pass  # no frame this second: print what there is
            except StopIteration:
                break
            if time.monotonic() >= next_print:
                _print(live, args, time.monotonic() - t0)
                next_print += PRINT_INTERVAL_S
        _print(live, args, time.monotonic() - t0)
    return 0


def _print(live, args, elapsed: float) -> None:
    s = live.live_stats.snapshot(dropped=live.stats.dropped)
    if args.json:
        print(json.dumps({"t": round(elapsed, 2), **s, "skips": live.stats.skips, "reports_sent": live.stats.reports}),
              flush=True)
    else:
        print(stats_line(s, elapsed), flush=True)
    sys.stdout.flush()
