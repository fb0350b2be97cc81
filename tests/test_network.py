"""The bitrate ladder and the latency budget over shaped links (issue 20; docs/NETWORK.md
"Measured"): a real server (our uvicorn protocol: TCP_NOTSENT_LOWAT, BBR) bound on a
ShapedLink's server address, real viewers in the client namespace (tests/support/netviewer.py,
receiving every record), a real HEVC ladder recording. One short test per profile, with
generous margins; the numbers are benchmarks/bench_network.py's.

To stay short the stream is small (2 views of 256 x 256: its rungs carry about a fifth of
the default profile's 40 / 28.5 / 9 Mbit/s) and each link's rates are divided by
:data:`SCALE` to match: the same round trips, loss and buffers, the same ratio of stream to
link (rung 1 uses 74% of `wifi` in both). Needs root and network namespaces (tests/support/netlab.py); skips with the reason
elsewhere."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from tests.support.servers import ServerThread, make_config
from tests.support.waiting import wait_for
from tests.support.netlab import NetlabUnavailable, ShapedLink, check_available, profile_of
from tests.support.netviewer import StatsPoller, collect, figures, start_viewer

pytestmark = [pytest.mark.serial, pytest.mark.timeout(240)]  # serial: network namespaces; rates and latencies

SCALE = 5.0  # link rates divided by this, for a stream about 5 x smaller than the default profile's
# ~7.9 / 5.7 / 1.9 Mbit/s at this size, and a half-resolution rung (docs/FORMAT.md 5.3) below
# the MSB's rate (the default profile: 40 / 28.5 / 17.5 / 9, half-resolution 5.3)
RUNGS = (24, 30, 51, (44, 2))
GOP = 15
LOWEST = len(RUNGS) - 1


@pytest.fixture(scope="module")
def ladder(tmp_path_factory) -> Path:
    try:
        check_available()
    except NetlabUnavailable as e:
        pytest.skip(str(e))
    from viewer_py.codec.sequence import encode_sequence
    from viewer_py.synth.performer import SyntheticPerformer
    from viewer_py.synth.profiles import Profile

    path = tmp_path_factory.mktemp("network") / "lad.t360"
    perf = SyntheticPerformer(Profile(views=2, width=256, height=256, fps=30))
    encode_sequence((perf.frame(i) for i in range(30)), path, rungs=list(RUNGS), codec="hevc", gop=GOP, fps=30,
                    profile="small", progress=False)
    return path


def scaled(name: str):
    p = profile_of(name)
    if p.down_mbit is None:
        return p
    return profile_of(p, down_mbit=p.down_mbit / SCALE, up_mbit=p.up_mbit / SCALE)


class Served:
    """A server on ``link`` playing ``recording`` (in this process, under our uvicorn
    protocol), and a poller of its viewer stats."""

    def __init__(self, link: ShapedLink, recording: Path, tmp: Path, **config):
        self.srv = ServerThread(make_config(tmp, recordings=[recording], **config), host=link.server_addr).start()
        self.url = f"ws://{link.server_addr}:{self.srv.port}/ws/{recording.stem}"
        self.poller = StatsPoller(self.srv.http, recording.stem, interval=0.2).__enter__()

    def rungs(self) -> list[int]:
        return [v["rung"] for v in self.poller.last()]

    def reached(self, rung: int, since_monotonic: float) -> bool:
        """Whether the viewer is at ``rung`` or was switched to it since ``since_monotonic``
        (the server runs in this process: one monotonic clock). A poll can miss a short stay
        (a busy machine's stall may step the viewer down again within a second); the
        server's switch history does not."""
        if self.rungs() == [rung]:
            return True
        return any(s["to_rung"] == rung and s["t"] >= since_monotonic for v in self.poller.last()
                   for s in (v.get("adaptation") or {}).get("recent_switches", []))

    def why(self) -> list:
        """The server's side, for a failure's message: each viewer's switches and estimates."""
        seen = next((vs for _, vs in reversed(self.poller.samples) if vs), [])  # (the last with viewers)
        return [{k: (v.get("adaptation") or {}).get(k) for k in ("recent_switches", "estimate_bps", "capacity_bps")}
                for v in seen]

    def close(self) -> None:
        self.poller.__exit__()
        self.srv.stop()


@pytest.fixture
def lab(tmp_path):
    opened: list = []

    def make(profile: str, recording: Path, **config):
        link = ShapedLink(scaled(profile))
        try:
            link.__enter__()
        except NetlabUnavailable as e:
            pytest.skip(str(e))
        opened.append(link)
        served = Served(link, recording, tmp_path / f"s{len(opened)}", **config)
        opened.append(served)
        return link, served

    yield make
    for x in reversed(opened):
        x.close()


def watch(link, served, seconds: float) -> dict:
    proc = start_viewer(link, served.url, seconds)
    run = collect(proc, seconds + 30)
    assert "frames" in run, run
    return run


def test_loopback_the_viewer_climbs_to_the_top_rung_and_stays(ladder, lab):
    link, served = lab("loopback", ladder)
    f = figures(watch(link, served, 8))
    assert f["rung_at_end"] == 0 and f["top_rung_share"] > 0.4, f
    assert f["fps"] >= 20 and f["latency_ms"]["p95"] < 500, f
    assert [s["to"] for s in f["switches"]] == sorted((s["to"] for s in f["switches"]), reverse=True), \
        f"not a climb: {f['switches']}"


def test_wifi_the_viewer_uses_the_link_below_the_top_rung_with_latency_bounded(ladder, lab):
    """8 Mbit/s (7.7 of TCP): rung 1 (5.7) fits, rung 0 (7.9) does not. The viewer leaves the
    lowest rung and delivers most of what the link carries (the lowest alone is 1.9), mostly
    not on rung 0 (a probe of it, backed off, is allowed: at rung 1 the samples are mostly
    app-limited), with the latency bounded."""
    link, served = lab("wifi", ladder)
    f = figures(watch(link, served, 10))
    why = (f, served.why())
    assert f["delivered_mbit"] > 4.5 and f["rung_share"].get(str(LOWEST), 0) < 0.5, why  # (most of the time above the lowest; a busy CI machine may cost one overflow)
    assert f["top_rung_share"] < 0.5, why
    assert f["fps"] >= 20 and f["latency_ms"]["p95"] < 1000, why


def test_lte_stays_below_the_top_rung_and_bounded_where_the_fixed_rate_falls_behind(ladder, lab):
    """lte at 2.4 Mbit/s: the ladder viewer gets a low rung with latency bounded; the
    fixed-rate system (rung 0 pinned, no latency budget) on an identical link falls seconds
    behind at once. Both run at the same time, each on a link of its own."""
    link, served = lab("lte", ladder)
    base_link, base = lab("lte", ladder, latency_budget_ms=0)
    p_ladder = start_viewer(link, served.url, 10)
    p_fixed = start_viewer(base_link, base.url + "?rung=0", 10)
    f, fixed = figures(collect(p_ladder, 40)), figures(collect(p_fixed, 40), top_rung=0)
    assert f["rung_at_end"] != 0 and f["top_rung_share"] < 0.3, f
    assert f["latency_ms"]["p95"] < 1000 and f["fps"] >= 15, f
    assert fixed["latency_ms"]["p95"] > 1500 and fixed["latency_ms"]["p95"] > 3 * f["latency_ms"]["p95"], (fixed, f)


def test_step_down_after_the_drop_and_back_to_the_top_after_the_recovery(ladder, lab):
    """step at a fifth: 20 Mbit/s, then 1.6 (below every full-resolution rung, which share the
    lossless MSB: only the half-resolution rung fits), then 20 again. The viewer plays the
    half-resolution rung during the drop."""
    link, served = lab("step", ladder)
    proc = start_viewer(link, served.url, 30)
    wait_for(lambda: served.rungs() == [0], timeout=12, interval=0.1, what="the viewer at the top rung")
    drop = time.time()
    link.set_rate(1.6)
    wait_for(lambda: served.rungs() and served.rungs()[0] > 0, timeout=4, interval=0.05,
             what="the viewer stepped down after the drop")
    wait_for(lambda: served.rungs() == [LOWEST], timeout=8, interval=0.1, what="the viewer at the lowest rung")
    at_lowest = time.time()
    wait_for(lambda: time.time() - at_lowest > 3 and served.rungs() == [LOWEST], timeout=6, interval=0.1,
             what="the viewer 3 s at the half-resolution rung")
    recover, recover_mono = time.time(), time.monotonic()
    link.set_rate(20)
    try:  # (one probe per rung from the half-resolution one: up to 4 steps)
        wait_for(lambda: served.reached(0, recover_mono), timeout=15, interval=0.1,
                 what="the viewer back at the top rung")
    except AssertionError as e:
        raise AssertionError(f"{e}; the server's side: {served.why()}") from None
    run = collect(proc, 20, stop=True)
    assert "frames" in run, run
    frames = run["frames"]
    # what the viewer got: a lower rung's frames soon after the drop, the top rung's again after the recovery
    down = next((x[0] for x in frames if x[0] >= drop and x[3] != 0), None)
    up = next((x[0] for x in frames if x[0] >= recover and x[3] == 0), None)
    assert down is not None and down - drop < 2.5, down and down - drop
    assert up is not None and up - recover < 15, up and up - recover
    # the half-resolution rung carried the drop: its frames came at most of the frame rate
    low = [x for x in frames if at_lowest + 1 <= x[0] < recover and x[3] == LOWEST]
    assert len(low) >= 15 * (recover - at_lowest - 1), (len(low), recover - at_lowest, served.why())


def test_lte_a_webrtc_viewer_gets_a_low_rung_with_latency_bounded(ladder, lab):
    """The per-viewer rung policy holds for a WebRTC viewer (aiortc data channel: SCTP over
    UDP, no TCP_INFO, so the server's link samples come from its send timing) as for the
    WebSocket one on the same lte link: a low rung, latency bounded, chosen by a controller of
    its own that switched."""
    link, served = lab("lte", ladder)
    # ICE on the link's server end only (server/webrtc.py; its address exists once the link does)
    served.srv.app.state.server.webrtc.hosts = [link.server_addr]
    run = collect(start_viewer(link, served.url, 10, webrtc=True), 45)
    assert "frames" in run, run
    f = figures(run)
    seen = next((vs for _, vs in reversed(served.poller.samples) if vs), [])  # (the last with viewers)
    why = (f, served.why(), [{k: v.get(k) for k in ("transport", "rung", "rung_switches", "overflows", "dropped")}
                             for v in seen])
    print("webrtc lte:", {k: f.get(k) for k in ("fps", "latency_ms", "top_rung_share", "rung_share", "rung_at_end",
                                                "delivered_mbit", "stalls", "skipped")}, why[1:])
    assert f["rung_at_end"] != 0 and f["top_rung_share"] < 0.3, why
    assert f["latency_ms"]["p95"] < 1000 and f["fps"] >= 15, why
    assert [v["transport"] for v in seen] == ["webrtc"], why
    ad = seen[0].get("adaptation") or {}
    assert ad.get("pinned") is None and ad.get("switches", 0) >= 1, why  # (its own controller, and it acted)
