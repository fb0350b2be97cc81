"""The rung controller (server/adaptation.py) against a simulated link, and the hub's
ladder viewers (server/hub.py): rungs switched only at keyframes, after that rung's header,
and the latency budget in time. Real links are in tests/test_network.py."""
from __future__ import annotations

import asyncio

import numpy as np
import pytest

from server.adaptation import RungController
from server.hub import Stream
from viewer_py.format.ladder import rung_header
from tests.support.records import ladder_header, ladder_record
from viewer_py.format.records import LadderRecord, Ranges, StreamHeader, parse_record, split_ladder

RATES = [45e6, 30e6, 20e6, 11e6]  # bit/s of a 4-rung ladder, best first
FPS = 30.0
GOP = 30


KEY_SHARE = 3.0  # a keyframe is this many times an average frame (the P-frames are smaller)


def frame_bits(rate, k):
    avg = rate / FPS
    if k % GOP == 0:
        return KEY_SHARE * avg
    return avg * (GOP - KEY_SHARE) / (GOP - 1)


def simulate(capacity, seconds, *, rates=RATES, pinned=None, report_fps=None, budget=0.3, rtt=0.03):
    """Frames at FPS through a link of ``capacity(t)`` bit/s with a FIFO in front of it (the
    viewer's queue plus the socket). Each frame is a burst; its send yields the sample a TCP
    sender would see: a burst longer than one bandwidth-delay product (or a backlog) measures
    the link (not app-limited); a shorter one is app-limited. Returns the controller and
    [(t, rung in effect, queue delay)] per frame; rung changes apply at keyframes only."""
    c = RungController(len(rates), lambda: rates, budget_s=budget, fps=FPS, pinned=pinned)
    backlog_bits = 0.0
    rung = c.rung
    out = []
    dt = 1 / FPS
    for k in range(int(seconds * FPS)):
        t = k * dt
        if k % GOP == 0:
            rung = c.decide(t)
        burst = frame_bits(rates[rung], k)
        backlog_bits += burst
        cap = capacity(t)
        sent = min(backlog_bits, cap * dt)
        app_limited = backlog_bits <= cap * dt and burst < cap * rtt
        backlog_bits -= sent
        delay = backlog_bits / cap
        c.on_sample(t + dt, delivery_bps=(sent / dt if app_limited else cap), app_limited=app_limited,
                    queue_delay_s=delay, rtt_s=0.03)
        if delay > budget:
            c.on_overflow(t + dt)
            backlog_bits = 0.0  # the hub drops the queue and waits for the next keyframe
        if report_fps is not None and k % 30 == 0:
            c.on_report(t, {"fps": report_fps})
        c.decide(t + dt)  # decisions between keyframes only record the wish
        out.append((t, rung, delay))
    return c, out


def rungs_after(trace, t0):
    return {r for t, r, _ in trace if t >= t0}


def test_unshaped_link_climbs_to_the_top_rung_and_stays():
    c, trace = simulate(lambda t: 1e9, 20)
    assert trace[-1][1] == 0
    first_top = next(t for t, r, _ in trace if r == 0)
    assert first_top <= 5.0, first_top
    assert rungs_after(trace, first_top) == {0}


@pytest.mark.parametrize("capacity,expected", [(40e6, 1), (12e6, 3), (25e6, 2)])
def test_steady_link_settles_on_the_best_fitting_rung_without_oscillating(capacity, expected):
    c, trace = simulate(lambda t: capacity, 66)
    settled = rungs_after(trace, 6.0)
    assert settled == {expected}, (capacity, settled, list(c.switches))
    assert max(d for t, _, d in trace if t >= 6.0) < 0.3


def test_step_down_within_a_second_and_back_to_the_top_within_five():
    drop, back = 10.0, 20.0
    cap = lambda t: 8e6 if drop <= t < back else 100e6  # noqa: E731
    c, trace = simulate(cap, 30, rates=[45e6, 30e6, 20e6, 6e6])
    down = next(t for t, r, _ in trace if t >= drop and r == 3)
    assert down - drop <= 1.0 + 1 / FPS, down
    up = next(t for t, r, _ in trace if t >= back and r == 0)
    assert up - back <= 5.0, up


def test_pinned_rung_never_moves():
    c, trace = simulate(lambda t: 5e6, 10, pinned=0)
    assert rungs_after(trace, 0) == {0}
    assert c.switch_count == 0


def test_a_viewer_that_cannot_decode_in_real_time_gets_a_lower_rung():
    c, trace = simulate(lambda t: 1e9, 20, report_fps=12.0)
    assert trace[-1][1] == len(RATES) - 1


# ---- the hub's ladder viewers ---------------------------------------------------------------
def publish(stream, data):
    rec, _ = parse_record(data)
    return stream.publish(data, rec)


def drain(viewer):
    out = []
    while viewer.queue:
        out.append(viewer.queue.popleft())
    return out


def test_split_ladder_gives_each_rung_its_own_frame_record():
    data = ladder_record(0)
    rungs = split_ladder(data)
    assert len(rungs) == 3
    for r, b in enumerate(rungs):
        rec, used = parse_record(b)
        assert used == len(b) and rec.msb == b"M0" and rec.lsb == b"L0-rung%d" % r and rec.keyframe


class ScriptedController(RungController):
    """A controller whose wish is set by the test."""

    def __init__(self, n):
        super().__init__(n, lambda: [0.0] * n, start_rung=0)
        self.wish = 0

    def decide(self, now, queue_delay_s=None):
        self.rung = self.wish
        return self.wish


def test_a_ladder_viewer_switches_only_at_keyframes_after_the_rungs_header():
    async def main():
        s = Stream("lad", ladder_header(), "ingest", queue_frames=90)
        ctl = ScriptedController(3)
        v = s.subscribe(controller=ctl)
        first = drain(v)
        assert first[0].data == rung_header(s.header, 0).to_bytes()
        for i in range(2):
            publish(s, ladder_record(i))
        ctl.wish = 2  # wanted mid-GOP: frames 2, 3 stay on rung 0
        for i in range(2, 6):
            publish(s, ladder_record(i))
        got = drain(v)
        kinds = [(it.kind, parse_record(it.data)[0]) for it in got]
        assert [k for k, _ in kinds] == ["frame"] * 4 + ["header", "frame", "frame"]
        assert [rec.lsb for k, rec in kinds if k == "frame"] == [
            b"L0-rung0", b"L1-rung0", b"L2-rung0", b"L3-rung0", b"L4-rung2", b"L5-rung2"]
        assert kinds[4][1].extra["rung"] == 2
        assert v.rung_switches == 1
    asyncio.run(main())


def test_a_frame_record_on_a_ladder_stream_is_refused_with_the_reason():
    s = Stream("lad", ladder_header(), "ingest")
    one = split_ladder(ladder_record(0))[0]
    with pytest.raises(ValueError, match="ladder of 3 rungs"):
        publish(s, one)
    s2 = Stream("lad2", ladder_header(3), "ingest")
    with pytest.raises(ValueError, match="carries 2 rungs"):
        publish(s2, ladder_record(0, n_rungs=2))


def test_the_latency_budget_skips_a_viewer_that_fell_behind_to_the_next_keyframe():
    async def main():
        s = Stream("b", ladder_header(1), "ingest", queue_frames=90)
        v = s.subscribe(budget_s=0.05)
        drain(v)
        publish(s, ladder_record(0, 1))
        publish(s, ladder_record(1, 1))
        v.joined_ns -= 80_000_000  # as if the queued frames had waited 80 ms: past the budget
        for it in v.queue:
            it.ingest_ns -= 80_000_000
        publish(s, ladder_record(2, 1))  # a P-frame: over budget, dropped with the queue
        assert v.overflows == 1 and v.waiting_for_keyframe and not [i for i in v.queue if i.kind == "frame"]
        publish(s, ladder_record(3, 1))
        publish(s, ladder_record(4, 1))  # the next keyframe: the viewer resumes there
        got = drain(v)
        assert [parse_record(i.data)[0].frame_index for i in got if i.kind == "frame"] == [4]
    asyncio.run(main())


# ---- through a real server ---------------------------------------------------------------------
def test_a_ladder_pushed_to_the_server_reaches_each_viewer_at_its_rung(tmp_path):
    """A producer pushes ladder records over /ingest; a viewer pinned with ?rung=1 gets
    exactly rung 1's frame records (after rung 1's header); ?rung=7 is refused with 4406
    naming the rungs; the stats show each viewer's rung and its controller."""
    from tests.support.servers import ServerThread, close_of, make_config, open_producer, open_viewer, recv_n
    from tests.support.waiting import wait_for

    srv = ServerThread(make_config(tmp_path, recordings=[])).start()
    try:
        prod = open_producer(f"{srv.ws}/ingest/lad")
        prod.send(ladder_header().to_bytes())
        prod.send(ladder_record(0))
        wait_for(lambda: srv.app.state.server.hub.get("lad") is not None, what="ladder stream")
        bad = open_viewer(f"{srv.ws}/ws/lad?rung=7")
        code, reason = close_of(bad)
        assert code == 4406 and "rungs 0..2" in reason, (code, reason)
        v = open_viewer(f"{srv.ws}/ws/lad?rung=1")
        auto = open_viewer(f"{srv.ws}/ws/lad")
        wait_for(lambda: len(srv.app.state.server.hub.get("lad").viewers) == 2, what="two viewers")
        for i in range(1, 9):
            prod.send(ladder_record(i))
        got = [parse_record(m)[0] for m in recv_n(v, 1 + 9)]  # header, the cached keyframe, 8 frames
        assert got[0].extra["rung"] == 1 and got[0].extra["ladder"] == ladder_header().extra["ladder"]
        frames = got[1:]
        assert [f.frame_index for f in frames] == list(range(9))
        assert all(f.lsb == b"L%d-rung1" % f.frame_index and f.msb == b"M%d" % f.frame_index for f in frames)
        first_auto = parse_record(recv_n(auto, 1)[0])[0]
        assert first_auto.extra["rung"] == 2  # the controller starts at the lowest rung and climbs
        status, stats = srv.get("/api/streams/lad/stats")
        assert status == 200
        pins = [(vs["rung"], vs["adaptation"]["pinned"]) for vs in stats["viewers"]]
        assert (1, 1) in pins and any(p is None for _, p in pins), pins
        assert all("estimate_bps" in vs["adaptation"] and "switches" in vs["adaptation"] for vs in stats["viewers"])
        for c in (v, auto, prod):
            c.close()
    finally:
        srv.stop()


def test_after_a_sudden_drop_the_drain_rate_picks_the_rung_that_fits_in_one_step():
    """100 Mbit/s, then 8: the EWMA still reads tens of Mbit/s (a stalled sender feeds it few
    samples), while the socket drains at the link's rate: the step down goes straight to the
    rung that fits (rung 4, 5 Mbit/s), not one rung per keyframe."""
    rates = RATES + [5e6]
    c = RungController(len(rates), lambda: rates, budget_s=0.3, fps=FPS, start_rung=0)
    sent = 0.0
    t = 0.0
    for _ in range(60):  # 2 s at the top rung on a fast link: the estimate reads 100 Mbit/s
        t += 1 / FPS
        sent += rates[0] / 8 / FPS
        c.on_sample(t, delivery_bps=100e6, app_limited=False, queue_delay_s=0.0, drained_bytes=int(sent))
    for _ in range(12):  # 0.4 s at 8 Mbit/s, the queue standing; no new delivery-rate sample
        t += 1 / FPS
        sent += 8e6 / 8 / FPS
        c.on_sample(t, delivery_bps=None, app_limited=False, queue_delay_s=0.2, drained_bytes=int(sent))
    assert c.estimate_bps > 50e6 and 7e6 < c.drain_bps < 9e6, (c.estimate_bps, c.drain_bps)
    assert c.decide(t) == 4, c.stats()["recent_switches"]
    assert c.stats()["drain_bps"] == round(c.drain_bps)


def test_a_half_resolution_rung_differs_from_the_others_only_as_its_header_declares():
    """The hub splits a revision-1.3 ladder record (the last rung with the half MSB), gives
    that rung's viewers a header of half the tile size, and refuses, naming the counts, a
    record whose half-resolution rungs are not the ones the header declares."""
    h = StreamHeader(codec="hevc", views=2, tile_width=64, tile_height=64, fps=30, gop=4,
                     extra={"ladder": [{"lsb_qp": 24}, {"lsb_qp": 38, "downsample": 2}]})
    s = Stream("half", h, "ingest")
    cams = np.zeros((2, 9), np.float32)
    cams[:, 0] = 1
    rng = Ranges(np.zeros(3, np.float32), np.ones(3, np.float32), -5.0, 0.0)
    good = LadderRecord(0, 1000.0, True, rng, cams, b"FULL", [b"L0", b"L1"], b"HALF", 1).to_bytes()
    item = publish(s, good)
    assert [parse_record(r)[0].msb for r in item.rungs] == [b"FULL", b"HALF"]
    half_header, _ = parse_record(s.header_for(1).data)
    assert (half_header.tile_width, half_header.tile_height, half_header.extra["rung"]) == (32, 32, 1)
    bad = LadderRecord(1, 1000.1, False, rng, cams, b"FULL", [b"L0", b"L1"]).to_bytes()
    with pytest.raises(ValueError, match="frame 1 carries 0 half-resolution rungs, the stream header's ladder declares 1"):
        publish(s, bad)


def test_a_step_down_on_a_standing_queue_skips_the_old_rungs_frames_to_the_new_keyframe():
    """The viewer's queue has held frames for longer than half the budget (its link stalled,
    no link sample came): at the next keyframe the controller steps down on that delay alone,
    and the hub skips the old rung's queued frames, so the new rung's header and keyframe go
    next instead of waiting behind them."""
    async def main():
        s = Stream("lad", ladder_header(), "ingest", queue_frames=90)
        ctl = RungController(3, lambda: [30e6, 20e6, 5e6], budget_s=1.0, fps=30, start_rung=0)
        v = s.subscribe(budget_s=1.0, controller=ctl)
        drain(v)
        for i in range(4):
            publish(s, ladder_record(i))  # a GOP at rung 0, none of it sent yet
        for it in v.queue:
            it.ingest_ns -= 600_000_000  # as if they had waited 600 ms: over half the budget
        v.joined_ns -= 600_000_000
        publish(s, ladder_record(4))  # keyframe
        got = [(i.kind, parse_record(i.data)[0]) for i in drain(v)]
        assert [k for k, _ in got] == ["header", "frame"], got
        assert got[0][1].extra["rung"] > 0 and got[1][1].frame_index == 4 and v.dropped == 4
        assert "queue delay" in ctl.switches[-1].why
    asyncio.run(main())


def test_an_overflow_after_the_sends_stalled_goes_to_the_rung_the_stall_fits():
    """The top rung on a fast link, then no link sample for 0.4 s (every send stuck behind a
    link that just dropped) and the budget overflows: nothing passed in that time, so the
    step goes to the lowest rung at once, not to the next one down."""
    rates = RATES + [5e6]
    c = RungController(len(rates), lambda: rates, budget_s=0.3, fps=FPS, start_rung=0)
    t, sent = 0.0, 0.0
    for _ in range(60):
        t += 1 / FPS
        sent += rates[0] / 8 / FPS
        c.on_sample(t, delivery_bps=100e6, app_limited=False, queue_delay_s=0.0, drained_bytes=int(sent))
    c.on_overflow(t + 0.4)
    assert c.rung == len(rates) - 1, c.stats()["recent_switches"]


def test_a_probe_that_makes_a_queue_stand_fails_before_the_queue_reaches_the_overuse_mark():
    """A rung 2.5% over the link (rung 0's 7.9 Mbit/s on 7.7 of TCP): its queue grows 25 ms
    a second and its samples straddle its rate (a token bucket lets bursts through above the
    rate), so the capacity filter never reads it low. The probe fails at the step-up mark
    (20% of the budget), not at the overuse mark (50%), and backs off."""
    rates = [7.9e6, 5.7e6, 1.9e6]
    c = RungController(3, lambda: rates, budget_s=0.3, fps=FPS, start_rung=1)
    t, dt = 0.0, 1 / FPS
    while c.rung == 1 and t < 10:  # app-limited at rung 1: no bottleneck measured, so a probe
        c.on_sample(t, delivery_bps=5.7e6, app_limited=True, queue_delay_s=0.005)
        c.decide(t)
        t += dt
    assert c.rung == 0 and c.switches[-1].why == "up", list(c.switches)
    probe_at, k = t, 0
    while c.rung == 0 and t < probe_at + 10:
        queue = 0.025 * (t - probe_at)
        c.on_sample(t, delivery_bps=8.2e6 if k % 10 == 0 else 7.7e6, app_limited=False, queue_delay_s=queue)
        c.decide(t, queue)
        t, k = t + dt, k + 1
    assert c.rung == 1, list(c.switches)
    assert t - probe_at < 0.3 * 0.5 / 0.025 - 2, (t - probe_at, list(c.switches))  # well before the overuse mark (6 s)
    assert "queue stand" in c.switches[-1].why, list(c.switches)
    assert c._probe_wait.get(0, 0) >= 2.0  # the next probe of rung 0 waits
