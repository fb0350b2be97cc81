"""Tele360 on shaped links (issue 20; docs/NETWORK.md "Measured"): the bitrate ladder and the
latency budget against the fixed-rate system, per link profile, with real viewers.

Per profile (tests/support/netlab.py: ``wifi``, ``lte``, ``step``, ``loopback``) and per
system:

- **ladder**: ``tele360 serve --recording lad.t360`` (a default-profile ladder recording,
  HEVC with a VP9 rendition, encoded once into ``cache/network/``) with the default latency
  budget (300 ms); the server picks each viewer's rung (server/adaptation.py);
- **fixed** (the baseline): the same server with ``--latency-budget-ms 0`` playing a
  single-rung recording of the ladder's top quality (QP 24): the system before issue 20.

The server binds the link's server address in this namespace; the viewers run in the
client namespace (tests/support/netviewer.py): ``--viewers`` Python viewers at once, one
decoding every frame (the SDK's live viewer, sending viewer reports) and the others only
receiving (this 2-core machine cannot decode several default-profile streams at 30 fps; the
receivers measure the link and the server). For ``step`` the rate schedule (100 -> 8 -> 100
Mbit/s) starts once the viewers are at the top rung. Then one headless Chromium
(SwiftShader WebGPU, VP9 rendition: this Chromium has no HEVC) per profile reading
``window.tele360.state``. The server's ``/api/streams/ID/stats`` is polled throughout
(rungs, switches and why, queue delay, estimate). Last, the paper profile (6 x 1024^2) with
Python viewers on the links that can carry it.

    python benchmarks/bench_network.py                       # ~15 minutes, results/network.json
    python benchmarks/bench_network.py --quick               # short runs, to try it (~5 minutes)
    python benchmarks/bench_network.py --profiles lte --no-browser --no-paper
    python benchmarks/bench_network.py --arms alone --no-browser --no-paper --server-path DIR  # another server/

Needs root (namespaces). The load average is recorded beside each run: other work on the
machine slows the decoding viewer, the server and the delay line.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.support import describe  # noqa: E402
from tests.support.servers import ServerProcess  # noqa: E402
from tests.support.netlab import PROFILES, ShapedLink, check_available  # noqa: E402
from tests.support.netviewer import StatsPoller, collect, figures, start_viewer  # noqa: E402

CACHE = ROOT / "cache" / "network"
RESULTS = ROOT / "benchmarks" / "results" / "network.json"
# LSB QPs, best first (hQP: a half-resolution rung): see docs/NETWORK.md "Measured" for their rates
RUNGS = ("24", "30", "38", "51", "h44")
GOP = 30
FIXED_QP = 24  # the fixed-rate system: the ladder's top quality, the demo's default
FRAMES = 90  # 3 s, looped (as the demo)
PAPER_FRAMES = 30
PAPER_RUNGS = (24, 51)
TOP_WAIT_S = 20.0  # step: how long the viewers may take to reach the top rung before the drop
STEP_OBSERVE_S = 25.0  # step: observed after the schedule started (drop at 5 s, recovery at 15 s)


def delay_line_cpu(link: ShapedLink) -> float | None:
    """CPU seconds the link's delay line used so far (None without one): the lab's own cost,
    which the viewers and the server share the machine with."""
    p = getattr(link, "_delayline", None)
    if p is None or p.poll() is not None:
        return None
    try:
        fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    # (the `ip netns exec` process execs python: the pid is the delay line itself)
    return round((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), 2)


def load() -> float:
    return os.getloadavg()[0]


def steal_ticks() -> int:
    return int(Path("/proc/stat").read_text().split("\n", 1)[0].split()[8])


# ---- recordings ----------------------------------------------------------------------------------
def encode(out: Path, maps: str, *args: str) -> None:
    if out.is_file():
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    cmd = [sys.executable, "-m", "tele360", "encode", maps, "-o", str(out), "--no-progress", "--force", *args]
    print(f"encoding {out.name}: {' '.join(cmd[3:])}", flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=3600)
    print(f"  {time.monotonic() - t0:.0f} s", flush=True)


def recording_rates(path: Path) -> dict:
    """Mean Mbit/s of the recording: the MSB once (and the half-resolution rungs' MSB), each
    rung (its MSB + its LSB), what a viewer of each rung gets; and of its keyframes (a
    keyframe burst is what a link sees first)."""
    from viewer_py.format.recording import RecordingReader
    from viewer_py.format.records import LadderRecord

    with RecordingReader(path) as r:
        fps = float(r.header.fps)
        n = len(r)
        msb = half_msb = n_half = 0
        lsb: list[int] = []
        key_sizes: list[int] = []
        for i in range(n):
            rec = r[i]
            lsbs = list(rec.lsbs) if isinstance(rec, LadderRecord) else [rec.lsb]
            if not lsb:
                lsb = [0] * len(lsbs)
            msb += len(rec.msb)
            if isinstance(rec, LadderRecord):
                half_msb += len(rec.half_msb)
                n_half = rec.n_half
            for k, x in enumerate(lsbs):
                lsb[k] += len(x)
            if rec.keyframe:
                key_sizes.append(len(rec.msb) + len(lsbs[0]))
    mbit = lambda b: round(8 * b * fps / n / 1e6, 2)  # noqa: E731
    k = len(lsb)
    return {"frames": n, "fps": fps, "msb_mbit": mbit(msb), "half_msb_mbit": mbit(half_msb), "half_rungs": n_half,
            "rung_mbit": [mbit((half_msb if i >= k - n_half else msb) + x) for i, x in enumerate(lsb)],
            "lsb_mbit": [mbit(x) for x in lsb],
            "top_keyframe_kbytes": round(sum(key_sizes) / max(1, len(key_sizes)) / 1e3, 1)}


def prepare(paper: bool, browser: bool = True) -> dict:
    """The recordings (cached under names that say their settings; the VP9 rendition only
    where the browser needs it)."""
    codecs = "hevc,vp9" if browser else "hevc"
    tag = f"{'-'.join(RUNGS)}-g{GOP}-{codecs.replace(',', '+')}"
    lad, fixed = CACHE / f"lad-{tag}.t360", CACHE / f"fixed-g{GOP}-{codecs.replace(',', '+')}.t360"
    encode(lad, f"synth:default:{FRAMES}", "--codec", codecs, "--rungs", ",".join(RUNGS), "--gop", str(GOP))
    encode(fixed, f"synth:default:{FRAMES}", "--codec", codecs, "--qp", str(FIXED_QP), "--gop", str(GOP))
    out = {"ladder": lad, "fixed": fixed}
    if paper:
        paper = CACHE / "paper.t360"
        encode(paper, f"synth:paper:{PAPER_FRAMES}", "--codec", "hevc", "--rungs", ",".join(map(str, PAPER_RUNGS)))
        out["paper"] = paper
    return out


# ---- one run: a server, viewers, the link ---------------------------------------------------------
SERVER_PATH: str | None = None  # --server-path: another server/ to run (e.g. the policy before a change)


def serve(link: ShapedLink, recording: Path, data_dir: Path, *extra: str) -> ServerProcess:
    srv = ServerProcess("--no-demo", "--recording", str(recording), "--data-dir", str(data_dir), "--no-progress",
                        *extra, host=link.server_addr, pythonpath=SERVER_PATH)
    stream = recording.stem
    deadline = time.monotonic() + 30
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    while True:
        try:
            with opener.open(f"{srv.http}/api/streams/{stream}", timeout=5) as r:
                if r.status == 200:
                    return srv
        except OSError:
            pass
        if time.monotonic() > deadline:
            srv.kill()
            raise RuntimeError(f"stream {stream} did not appear:\n{''.join(srv.lines[-20:])}")
        time.sleep(0.2)


def server_view(poller: StatsPoller) -> dict:
    """Per viewer id: its last stats, and what the poller saw, [time, rung, queue delay ms,
    estimate bit/s, capacity bit/s, overflows, bytes sent] twice a second."""
    out: dict = {}
    for t, viewers in poller.samples:
        for v in viewers:
            d = out.setdefault(str(v["id"]), {"timeline": []})
            d["last"] = v
            a = v.get("adaptation") or {}
            d["timeline"].append([round(t, 3), v["rung"], v.get("queue_delay_ms"), a.get("estimate_bps"),
                                  a.get("capacity_bps"), v.get("overflows"), v.get("bytes_sent")])
    return out


def common_mode_downs(server: dict, within_s: float = 0.1) -> dict:
    """Steps down the server made for several viewers at once (within ``within_s``). Each
    viewer has a link of its own, so a down shared by viewers on different links was caused
    by the server (a busy machine stalled it), not by a link."""
    downs = sorted((s["t"], vid) for vid, v in server.items()
                   for s in (v["last"].get("adaptation") or {}).get("recent_switches", []) if s["to_rung"] > s["from_rung"])
    shared = set()
    for (t1, v1), (t2, v2) in zip(downs, downs[1:]):
        if v1 != v2 and t2 - t1 <= within_s:
            shared.update({(t1, v1), (t2, v2)})
    return {"downs": len(downs), "shared_with_another_viewer": len(shared)}


def wait_top(poller: StatsPoller, n: int, timeout: float) -> float | None:
    """Seconds until ``n`` viewers are at rung 0 (None: not within ``timeout``)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if sum(1 for v in poller.last() if v["rung"] == 0) >= n:
            return round(time.monotonic() - t0, 2)
        time.sleep(0.1)
    return None


def step_figures(run: dict, drop_at: float, recover_at: float, top: int = 0, lowest: int | None = None) -> dict:
    """The step's goals, from a viewer's frames: seconds from the drop to its first frame below
    ``top`` and to its first at ``lowest`` (the rung that fits the drop), and from the
    recovery to its first frame at ``top`` again (None: never)."""
    frames = run.get("frames") or []
    down = next((f[0] for f in frames if f[0] >= drop_at and f[3] != top), None)
    low = next((f[0] for f in frames if f[0] >= drop_at and f[3] == lowest), None) if lowest is not None else None
    up = next((f[0] for f in frames if f[0] >= recover_at and f[3] == top), None)
    during = [(f[0] - f[1]) * 1e3 for f in frames if drop_at + 1 <= f[0] < recover_at]
    after = [(f[0] - f[1]) * 1e3 for f in frames if recover_at + 5 <= f[0]]
    from tests.support.netviewer import percentile

    def r(v):
        return None if v is None else round(v, 1)
    return {"down_after_s": None if down is None else round(down - drop_at, 3),
            "lowest_after_s": None if low is None else round(low - drop_at, 3),
            "rungs_during_drop": sorted({f[3] for f in frames if drop_at + 2 <= f[0] < recover_at}),
            "top_again_after_s": None if up is None else round(up - recover_at, 3),
            "latency_p95_ms_during_drop": r(percentile(during, 95)),
            "latency_p95_ms_after_recovery": r(percentile(after, 95)),
            "frames_during_drop": sum(1 for f in frames if drop_at <= f[0] < recover_at)}


def python_run(profile: str, recording: Path, system: str, *, viewers: int, seconds: float, decoders: int = 1) -> dict:
    """``viewers`` Python viewers (``decoders`` of them decoding) of ``recording``, each behind
    a link of its own shaped as ``profile`` (one server, bound on the first link's address),
    for about ``seconds``."""
    extra = ("--latency-budget-ms", "0") if system == "fixed" else ()
    stream = recording.stem
    res: dict = {"profile": profile, "system": system, "viewers": viewers, "decoders": decoders,
                 "load_start": round(load(), 2)}
    steal0 = steal_ticks()
    step = bool(PROFILES[profile].schedule)
    with tempfile.TemporaryDirectory(prefix="t360net") as tmp, contextlib.ExitStack() as stack:
        links = [stack.enter_context(ShapedLink(profile)) for _ in range(viewers)]
        for link in links[1:]:
            link.route_to(links[0].server_addr)
        srv = serve(links[0], recording, Path(tmp), *extra)
        try:
            url = f"ws://{links[0].server_addr}:{srv.port}/ws/{stream}"
            run_s = (TOP_WAIT_S + STEP_OBSERVE_S) if step else seconds
            with StatsPoller(srv.http, stream) as poller:
                procs = [start_viewer(link, url, run_s, decode=i < decoders) for i, link in enumerate(links)]
                if step:
                    # (a decoding viewer below the frame rate is held low by its own reports)
                    res["top_after_s"] = wait_top(poller, max(1, viewers - decoders), TOP_WAIT_S) \
                        if system == "ladder" else None
                    scheds = [stack.enter_context(link.schedule()) for link in links]
                    for sc in scheds:
                        sc.wait(30)
                    offset = time.time() - time.monotonic()
                    res["schedule"] = [(round(t + offset, 3), m) for t, m in scheds[0].applied]
                runs = [collect(p, run_s + 60) for p in procs]
                res["links"] = [link.stats() for link in links]
                res["delay_line_cpu_s"] = [delay_line_cpu(link) for link in links]
        finally:
            srv.kill(15)
        res["server"] = server_view(poller)
        fps = [f for _, f in poller.ingest[4:] if f is not None]  # (after the first 2 s)
        res["ingest_fps"] = {"min": min(fps, default=None), "median": sorted(fps)[len(fps) // 2] if fps else None}
        res["server_log_tail"] = [x.rstrip() for x in srv.lines[-5:]]
    res["load_end"] = round(load(), 2)
    res["steal_ticks"] = steal_ticks() - steal0
    res["common_mode_downs"] = common_mode_downs(res["server"])
    res["clients"] = []
    for run in runs:
        c = {"mode": run.get("mode"), "error": run.get("error"), "stderr": run.get("stderr")}
        if "frames" in run:
            top = 0 if system == "ladder" else None  # (the fixed system's frames have no rung)
            c.update(figures(run, top_rung=top))
            if step:
                c["step"] = step_figures(run, res["schedule"][1][0], res["schedule"][2][0], top=top,
                                         lowest=len(RUNGS) - 1 if system == "ladder" else None)
            if run.get("mode") == "decode":
                c["reports_sent"] = run.get("reports_sent")
                c["client_dropped"] = run.get("client_dropped")
        res["clients"].append({k: v for k, v in c.items() if v is not None})
    return res


# ---- the browser -------------------------------------------------------------------------------
BROWSER_PROBE = """
() => {
  // every change of framesShown, polled every 5 ms: the gaps between shown frames
  window.__netbench = {shown: []};
  let last = -1;
  setInterval(() => {
    const s = window.tele360 && window.tele360.state;
    if (!s || s.framesShown === last) return;
    last = s.framesShown;
    window.__netbench.shown.push([Date.now() / 1000, s.framesShown, s.frameIndex, s.rung]);
  }, 5);
}
"""

BROWSER_STATE = """
() => {
  const s = window.tele360.state, st = window.tele360.stats;
  return {fps: s.fps, framesShown: s.framesShown, framesReceived: s.framesReceived, framesDropped: s.framesDropped,
          latencyMs: s.latencyMs, latencyP95Ms: s.latencyP95Ms, behindMs: s.behindMs, rung: s.rung, rungs: s.rungs,
          rungSwitches: s.rungSwitches, codec: s.codec, mode: s.mode, connection: s.connection,
          reportsSent: s.reportsSent, stages: st.stages, gpuFrameMs: st.gpuFrameMs, bitrateBps: st.bitrateBps,
          bytesReceived: st.bytesReceived, quality: s.quality && {width: s.quality.width, height: s.quality.height}};
}
"""


def browser_run(profile: str, recording: Path, system: str, *, seconds: float) -> dict:
    from tests.browser_support import Browser, chromium_path

    chromium = chromium_path()
    if chromium is None:
        return {"profile": profile, "system": system, "error": "no chromium on PATH"}
    extra = ("--latency-budget-ms", "0") if system == "fixed" else ()
    stream = recording.stem
    res: dict = {"profile": profile, "system": system, "load_start": round(load(), 2)}
    with tempfile.TemporaryDirectory(prefix="t360net") as tmp, ShapedLink(profile) as link:
        srv = serve(link, recording, Path(tmp), *extra)
        origin = f"http://{link.server_addr}:{srv.port}"
        wrapper = link.write_client_wrapper(Path(tmp) / "chromium-in-client", chromium)
        browser = None
        try:
            browser = Browser(str(wrapper), extra_flags=[f"--unsafely-treat-insecure-origin-as-secure={origin}"])
            page = browser.new_page(viewport=(640, 480))
            with StatsPoller(srv.http, stream) as poller:
                t_open = time.time()
                page.goto(f"{origin}/view/{stream}")
                page.evaluate(BROWSER_PROBE)
                page.wait_for_function("() => window.tele360 && window.tele360.state.framesShown > 0",
                                       timeout=90_000)
                res["first_frame_s"] = round(time.time() - t_open, 2)
                timeline = []
                end = time.monotonic() + seconds
                step = bool(PROFILES[profile].schedule)
                sched = link.schedule() if step else None
                while time.monotonic() < end:
                    timeline.append([round(time.time(), 3), page.evaluate(BROWSER_STATE)])
                    page.wait_for_timeout(1000)
                if sched is not None:
                    offset = time.time() - time.monotonic()
                    res["schedule"] = [(round(t + offset, 3), m) for t, m in sched.applied]
                    sched.stop()
                shown = page.evaluate("() => window.__netbench.shown")
                res["log"] = page.tele360_log[-10:]
        except Exception as e:  # noqa: BLE001 - a browser failure is a result, not a crash of the bench
            res["error"] = f"{type(e).__name__}: {e}"[:1000]
            shown, timeline = [], []
            poller = None
        finally:
            if browser is not None:
                browser.close()
            srv.kill(15)
        if poller is not None:
            res["server"] = server_view(poller)
    res["load_end"] = round(load(), 2)
    res["timeline"] = timeline
    res.update(browser_figures(shown, timeline))
    return res


def browser_figures(shown: list, timeline: list) -> dict:
    """From the page's shown-frame log and the state polled each second."""
    from tests.support.netviewer import STALL_S, WARMUP_S

    if len(shown) < 2:
        return {"shown_frames": len(shown)}
    t0 = shown[0][0] + WARMUP_S
    t_end = timeline[-1][0] if timeline else shown[-1][0]
    win = [x for x in shown if x[0] >= t0]
    frames = (win[-1][1] - win[0][1]) if len(win) >= 2 else 0
    rungs = [x[3] for x in shown]
    first_switch = next((b[0] for a, b in zip(shown, shown[1:]) if b[3] != a[3]), t0)
    gaps = [b[0] - a[0] for a, b in zip(shown, shown[1:]) if a[0] >= first_switch]
    last = timeline[-1][1] if timeline else {}
    p95s = [s["latencyP95Ms"] for _, s in timeline if s.get("latencyP95Ms") is not None]
    draws = [s["stages"].get("draw") for _, s in timeline if s.get("stages") and s["stages"].get("draw") is not None]
    return {
        "shown_frames": shown[-1][1], "fps_shown": round(frames / max(1e-6, t_end - t0), 2),
        "stalls": sum(1 for g in gaps if g > STALL_S), "max_gap_ms": round(max(gaps, default=0) * 1e3, 1),
        "rung_switches": sum(1 for a, b in zip(rungs, rungs[1:]) if a != b), "rung_at_end": last.get("rung"),
        "latency_p95_ms_last": last.get("latencyP95Ms"), "latency_p50_ms_last": last.get("latencyMs"),
        "latency_p95_ms_median_of_polls": sorted(p95s)[len(p95s) // 2] if p95s else None,
        "draw_ms_median": sorted(draws)[len(draws) // 2] if draws else None,
        "gpu_frame_ms_last": last.get("gpuFrameMs"), "delivered_mbit_last": round((last.get("bitrateBps") or 0) / 1e6, 2),
        "codec": last.get("codec"), "mode": last.get("mode"), "canvas": last.get("quality"),
    }


# ---- the whole benchmark ----------------------------------------------------------------------------
def main(argv=None) -> int:
    global SERVER_PATH, RUNGS, GOP
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profiles", default="wifi,lte,step,loopback")
    ap.add_argument("--viewers", type=int, default=4, help="Python viewers at once (one decodes)")
    ap.add_argument("--seconds", type=float, default=63.0, help="a steady link's run (the issue: 60 s after the first 3)")
    ap.add_argument("--many-seconds", type=float, default=30.0, help="the run with --viewers at once")
    ap.add_argument("--baseline-seconds", type=float, default=30.0)
    ap.add_argument("--browser-seconds", type=float, default=20.0)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--arms", default="alone,many,fixed",
                    help="the Python runs per profile: alone (one receiving viewer), many (--viewers, one decoding), "
                         "fixed (the fixed-rate system)")
    ap.add_argument("--no-paper", action="store_true")
    ap.add_argument("--quick", action="store_true", help="short runs (15 s), no paper profile")
    ap.add_argument("-o", "--output", type=Path, default=RESULTS)
    ap.add_argument("--server-path", type=Path, default=None, metavar="DIR",
                    help="a folder holding another version of server/ (e.g. `git archive REV server | tar -x -C DIR`): "
                         "the servers run it, to compare a change's before and after")
    ap.add_argument("--tables", type=Path, metavar="JSON", help="print the markdown tables of a results file and exit")
    ap.add_argument("--rungs", default=",".join(RUNGS),
                    help=f"the ladder's rungs, as tele360 encode --rungs (default {','.join(RUNGS)})")
    ap.add_argument("--gop", type=int, default=GOP, help=f"frames per GOP of the recordings (default {GOP})")
    a = ap.parse_args(argv)
    if a.tables:
        print(tables(json.loads(a.tables.read_text())))
        return 0
    check_available()
    RUNGS, GOP = tuple(x.strip() for x in a.rungs.split(",")), a.gop
    if a.server_path is not None:
        if not (a.server_path / "server" / "adaptation.py").is_file():
            ap.error(f"--server-path {a.server_path}: no server/adaptation.py there")
        SERVER_PATH = str(a.server_path.resolve())
    if a.quick:
        a.seconds = a.many_seconds = a.baseline_seconds = a.browser_seconds = 15.0
        a.no_paper = True
    profiles = [p.strip() for p in a.profiles.split(",") if p.strip()]
    if not set(a.arms.split(",")) <= {"alone", "many", "fixed"}:
        ap.error(f"--arms {a.arms}: a comma-separated choice of alone, many, fixed")
    for p in profiles:
        if p not in PROFILES:
            ap.error(f"unknown profile {p!r} (known: {', '.join(PROFILES)})")
    t_start = time.time()
    recs = prepare(paper=not a.no_paper, browser=not a.no_browser)
    out: dict = {"machine": describe(), "server_path": SERVER_PATH, "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t_start)),
                 "load_start": round(load(), 2), "rungs_qp": list(RUNGS), "gop": GOP, "fixed_qp": FIXED_QP,
                 "recordings": {k: {"file": str(v.relative_to(ROOT)), "hevc": recording_rates(v)} for k, v in recs.items()},
                 "python": [], "browser": [], "paper": []}
    for k in ("ladder", "fixed"):
        vp9 = recs[k].with_name(recs[k].stem + ".vp9.t360")
        if vp9.is_file():
            out["recordings"][k]["vp9"] = recording_rates(vp9)
    print(json.dumps(out["recordings"], indent=1), flush=True)

    def save():
        out["seconds"] = round(time.time() - t_start)
        a.output.parent.mkdir(parents=True, exist_ok=True)
        a.output.write_text(json.dumps(out, indent=1) + "\n")

    # (system, viewers, decoders, seconds): one receiving viewer alone (what the link does), then
    # several at once with one decoding (what this machine does), then the fixed-rate system
    arms = {"alone": ("ladder", 1, 0, a.seconds), "many": ("ladder", a.viewers, 1, a.many_seconds),
            "fixed": ("fixed", 1, 0, a.baseline_seconds)}
    arms = [arms[k] for k in a.arms.split(",")]
    for profile in profiles:
        for system, viewers, decoders, secs in arms:
            print(f"python {profile} {system} ({viewers} viewers, {decoders} decoding, load {load():.1f})", flush=True)
            r = python_run(profile, recs[system], system, viewers=viewers, decoders=decoders, seconds=secs)
            out["python"].append(r)
            print("  " + summary_line(r), flush=True)
            save()
    if not a.no_browser:
        for profile in profiles:
            print(f"browser {profile} ladder (load {load():.1f})", flush=True)
            r = browser_run(profile, recs["ladder"], "ladder", seconds=a.browser_seconds)
            out["browser"].append(r)
            print("  " + json.dumps({k: r.get(k) for k in ("fps_shown", "latency_p95_ms_last", "rung_at_end",
                                                           "rung_switches", "stalls", "draw_ms_median", "error")}), flush=True)
            save()
    if not a.no_paper:
        for profile, viewers, decoders in (("loopback", 2, 1), ("wifi", 1, 0), ("lte", 1, 0)):
            print(f"python paper {profile} ladder (load {load():.1f})", flush=True)
            r = python_run(profile, recs["paper"], "ladder", viewers=viewers, seconds=20.0, decoders=decoders)
            out["paper"].append(r)
            print("  " + summary_line(r), flush=True)
            save()
    out["load_end"] = round(load(), 2)
    save()
    print(tables(out))
    print(f"wrote {a.output} ({out['seconds']} s)")
    return 0


# ---- the tables (docs/NETWORK.md "Measured", README) ------------------------------------------
def _runs(out: dict, system: str, viewers: int | None = None, key: str = "python") -> dict:
    """profile -> the run of ``system`` (with ``viewers`` viewers, when given)."""
    return {r["profile"]: r for r in out.get(key, []) if r["system"] == system
            and (viewers is None or r.get("viewers") == viewers)}


def _receivers(run: dict) -> list[dict]:
    return [c for c in run.get("clients", []) if c.get("mode") == "receive" and "fps" in c and "latency_ms" in c]


def _decoder(run: dict) -> dict | None:
    return next((c for c in run.get("clients", []) if c.get("mode") == "decode" and "latency_ms" in c), None)


def _v(x, fmt="{:.0f}"):
    return "–" if x is None else fmt.format(x)


def _fps_p95(c: dict | None, rung: bool = False) -> str:
    if not c:
        return "–"
    return f"{c['fps']:.1f}, {_v(c['latency_ms']['p95'])}" + (f", rung {c.get('rung_at_end')}" if rung else "")


def _decoder_cell(d: dict | None) -> str:
    if not d:
        return "–"
    lat = d["latency_ms"]
    return f"{d['fps']:.1f}, {_v(lat['p50'])} / {_v(lat['p95'])}, rung {d.get('rung_at_end')}, {d.get('client_dropped')} dropped"


def _browser_cell(b: dict | None) -> str:
    if not b:
        return "–"
    return f"{_v(b.get('fps_shown'), '{:.2f}')}, {_v(b.get('latency_p95_ms_median_of_polls'))}"


def tables(out: dict) -> str:
    """The results as markdown: the profile table (one row per profile), the step, several
    viewers at once, the fixed-rate system, the browser, the paper profile."""
    alone, many, fixed = _runs(out, "ladder", 1), _runs(out, "ladder"), _runs(out, "fixed")
    many = {p: r for p, r in many.items() if r.get("viewers", 1) > 1}
    browser = _runs(out, "ladder", key="browser")
    order = [p for p in ("wifi", "lte", "step", "loopback") if p in alone]
    lines = ["| profile | fps | glass-to-glass latency p95 (ms) | stalls | rung switches | delivered Mbit/s | "
             "rung at end | fixed-rate system: fps, latency p95 (ms) | decoding viewer: fps, latency p95 (ms), rung | "
             "browser: fps, capture -> present p95 (ms) |", "|" + "---|" * 10]
    for p in order:
        c = _receivers(alone[p])[0]
        f = (_receivers(fixed[p]) or [None])[0] if p in fixed else None
        d = _decoder(many[p]) if p in many else None
        b = browser.get(p)
        sw = f"{c['rung_switches']} ({c['rung_switches_after_steady']} after 3 s)"
        lines.append(
            f"| `{p}` | {c['fps']:.1f} | {_v(c['latency_ms']['p95'])} | {c['stalls']} (longest gap {c['max_gap_ms']:.0f} ms) "
            f"| {sw} | {c['delivered_mbit']:.1f} | {c.get('rung_at_end')} "
            f"| {_fps_p95(f)} | {_fps_p95(d, rung=True)} | {_browser_cell(b)} |")
    text = ["\n".join(lines)]
    if "step" in alone:
        st = alone["step"]
        rows = ["| viewer | top rung reached after (s) | down after the drop (s) | top rung again after the recovery (s) | "
                "latency p95 during the drop (ms) | after (ms) | frames during the 10 s drop |", "|---|---|---|---|---|---|---|"]
        for name, run in (("ladder, alone", st), ("ladder, with 3 others", many.get("step")),
                          ("fixed-rate system", fixed.get("step"))):
            if not run:
                continue
            for c in _receivers(run)[:1]:
                s = c.get("step") or {}
                rows.append(f"| {name} | {_v(run.get('top_after_s'), '{:.1f}')} | {_v(s.get('down_after_s'), '{:.2f}')} "
                            f"| {_v(s.get('top_again_after_s'), '{:.2f}')} | {_v(s.get('latency_p95_ms_during_drop'))} "
                            f"| {_v(s.get('latency_p95_ms_after_recovery'))} | {s.get('frames_during_drop')} |")
        text.append("\n".join(rows))
    if many:
        rows = ["| profile | receiving viewers: fps (lowest) | latency p95 (ms, highest) | rung switches (each) | "
                "stalls (each) | delivered Mbit/s (each) | downs shared by viewers on different links | "
                "decoding viewer: fps, p50 / p95 (ms), rung at end, dropped | load average |", "|" + "---|" * 8]
        for p in order:
            r = many.get(p)
            if not r:
                continue
            rc, d = _receivers(r), _decoder(r)
            cm = r.get("common_mode_downs") or {}
            rows.append(
                f"| `{p}` | {min(c['fps'] for c in rc):.1f} | {_v(max(c['latency_ms']['p95'] for c in rc))} "
                f"| {', '.join(str(c['rung_switches']) for c in rc)} | {', '.join(str(c['stalls']) for c in rc)} "
                f"| {', '.join('%.1f' % c['delivered_mbit'] for c in rc)} "
                f"| {cm.get('shared_with_another_viewer', 0)} of {cm.get('downs', 0)} | {_decoder_cell(d)} "
                f"| {r['load_start']:.1f} -> {r['load_end']:.1f} |")
        text.append("\n".join(rows))
    if fixed:
        rows = ["| profile | fixed-rate system: fps | latency p50 / p95 (ms) | p50 of the last 5 s (ms) | stalls | "
                "frames skipped | delivered Mbit/s |", "|---|---|---|---|---|---|---|"]
        for p in order:
            for c in _receivers(fixed.get(p) or {})[:1]:
                lat = c["latency_ms"]
                rows.append(f"| `{p}` | {c['fps']:.1f} | {_v(lat['p50'])} / {_v(lat['p95'])} | {_v(lat['last_5s_p50'])} "
                            f"| {c['stalls']} (longest {c['max_gap_ms']:.0f} ms) | {c['skipped']} | {c['delivered_mbit']:.1f} |")
        text.append("\n".join(rows))
    if browser:
        rows = ["| profile | browser: frames shown per second | capture -> present p95 (ms) | SwiftShader draw (ms) | "
                "first frame after (s) | rung at end | rung switches | Mbit/s received |", "|---|---|---|---|---|---|---|---|"]
        for p in order:
            b = browser.get(p)
            if b:
                rows.append(f"| `{p}` | {_v(b.get('fps_shown'), '{:.2f}')} | {_v(b.get('latency_p95_ms_median_of_polls'))} "
                            f"| {_v(b.get('draw_ms_median'))} | {_v(b.get('first_frame_s'), '{:.1f}')} | {b.get('rung_at_end')} "
                            f"| {b.get('rung_switches')} | {_v(b.get('delivered_mbit_last'), '{:.1f}')} |"
                            + (f" ({b['error']})" if b.get("error") else ""))
        text.append("\n".join(rows))
    if out.get("paper"):
        rows = ["| paper profile | fps (receiving) | latency p95 (ms) | rung at end | delivered Mbit/s | stalls | "
                "decoding viewer: fps, p95 (ms) |", "|---|---|---|---|---|---|---|"]
        for r in out["paper"]:
            rc, d = _receivers(r), _decoder(r)
            if rc:
                c = rc[0]
                rows.append(f"| `{r['profile']}` | {c['fps']:.1f} | {_v(c['latency_ms']['p95'])} | {c.get('rung_at_end')} "
                            f"| {c['delivered_mbit']:.1f} | {c['stalls']} "
                            f"| {_fps_p95(d)} |")
        text.append("\n".join(rows))
    return "\n\n".join(text)


def summary_line(r: dict) -> str:
    parts = []
    for c in r["clients"]:
        if "error" in c:
            parts.append(f"{c.get('mode')}: {c['error']}")
            continue
        lat = c["latency_ms"]
        parts.append(f"{c['mode']}: {c['fps']} fps, p50 {lat['p50']} p95 {lat['p95']} ms, {c['rung_switches']} sw, "
                     f"end rung {c.get('rung_at_end')}, {c['delivered_mbit']} Mbit/s, stalls {c['stalls']}"
                     + (f", step {c['step']}" if "step" in c else ""))
    return " | ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
