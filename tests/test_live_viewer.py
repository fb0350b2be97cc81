"""The Python live viewer of a bitrate ladder (viewer_py/transport/live.py, live_stats.py):
every frame carries its glass-to-glass latency and rung; unpinned, the server's rung
controller starts it at the lowest rung and climbs to rung 0 on this unshaped link, and after
each switch the decoded Gaussians equal decoding that rung's own stream from the switch's
keyframe; ``rung=`` pins a rung over the WebSocket and WebRTC; the viewer's reports reach the
server; ``tele360 watch`` and ``tele360 snapshot`` print the figures. A real server playing a
real VP9 ladder recording (tiny profile) whose lowest rung is at half resolution; and the
client's latency budget against a deliberately slow consumer."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.support.servers import ServerThread, make_config, write_ladder_recording
from tests.support.waiting import wait_for
from viewer_py.decode.frames import iter_recording
from viewer_py.transport.live import LiveError, open_live

pytestmark = pytest.mark.timeout(240)

GOP = 5
RUNGS = 3
QPS = (24, 32, (44, 2))  # the lowest rung at half resolution (docs/FORMAT.md 5.3, revision 1.3)


@pytest.fixture(scope="module")
def ladder_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("live_ladder")
    path = write_ladder_recording(d / "lad.t360", gop=GOP, qps=QPS)
    srv = ServerThread(make_config(d, recordings=[path])).start()
    yield srv, path
    srv.stop()


def same_gaussians(got, want) -> None:
    """The decoded Gaussians are the same: views, pixels, ranges and every integer code."""
    assert got.frame_index == want.frame_index
    np.testing.assert_array_equal(got.view, want.view)
    np.testing.assert_array_equal(got.pixel, want.pixel)
    np.testing.assert_array_equal(got.ranges.as_array(), want.ranges.as_array())
    assert got.codes.equals(want.codes), f"frame {got.frame_index}: codes differ from the rung's own stream"


def rung_segments(frames):
    """[(rung, [frames...])]: runs of consecutive frames at one rung, in arrival order."""
    out = []
    for f in frames:
        if out and out[-1][0] == f.rung:
            out[-1][1].append(f)
        else:
            out.append((f.rung, [f]))
    return out


def first_gop(seg):
    """The frames of ``seg`` (a run at one rung starting at a keyframe) in its first GOP."""
    k = seg[0].frame_index
    return [f for f in seg if k <= f.frame_index < k + GOP][:GOP]


def check_decodes_as_the_rungs_own_stream(path, rung, seg) -> None:
    """``seg``'s first GOP equals rung ``rung`` of the recording decoded alone from its keyframe."""
    assert seg[0].record.keyframe, f"rung {rung} started at frame {seg[0].frame_index}, not at a keyframe"
    gop = first_gop(seg)
    want = {w.frame_index: w for w in iter_recording(path, start_frame=gop[0].frame_index,
                                                      stop_frame=gop[-1].frame_index, rung=rung)}
    for f in gop:
        same_gaussians(f, want[f.frame_index])


def test_unpinned_viewer_climbs_to_rung_0_and_each_rung_decodes_as_its_own_stream(ladder_server):
    srv, path = ladder_server
    frames = []
    with open_live(f"{srv.ws}/ws/lad", timeout=20) as live:
        def climbed():
            frames.append(live.next_frame(30))
            segs = rung_segments(frames)
            return len(segs) >= 2 and segs[-1][0] == 0 and len(segs[-1][1]) >= GOP

        wait_for(climbed, timeout=90, interval=0, what="the viewer at rung 0 for a GOP")
        stats = live.live_stats.snapshot(dropped=live.stats.dropped)
        # the viewer's reports reach the server (once a second over the WebSocket)
        wait_for(lambda: live.stats.reports >= 2, timeout=10, what="two reports sent")
        status, st = srv.get("/api/streams/lad/stats")
        assert status == 200
        (viewer,) = st["viewers"]
        report = viewer["report"]
        assert set(report) <= {"type", "fps", "latency_ms", "latency_p95_ms", "behind_ms", "rung", "dropped", "late"}
        assert report["type"] == "report" and report["fps"] >= 0 and report["rung"] in range(RUNGS), report
    # every frame: its latency (capture -> decoded, one clock here) and its rung of 3
    for f in frames:
        assert f.live is not None and f.live.rungs == RUNGS and f.rung == f.live.rung in range(RUNGS)
        assert 0 <= f.live.latency_ms < 10_000 and f.live.behind_ms >= f.live.latency_ms, f.live
    assert stats["latency_ms"] is not None and stats["latency_p95_ms"] >= stats["latency_ms"]
    assert stats["rung"] == 0 and stats["rungs"] == RUNGS
    segs = rung_segments(frames)
    assert frames[0].rung > 0, "the controller starts a viewer below the top rung"
    assert [r for r, _ in segs] == sorted({r for r, _ in segs}, reverse=True), f"not a climb: {[r for r, _ in segs]}"
    assert stats["rung_switches"] == len(segs) - 1 >= 1
    # from the joiner's keyframe and after each switch: the rung's frames from its keyframe on
    # are exactly that rung's own stream decoded from that keyframe (the recording's rung, as
    # `tele360 decode --rung` plays it)
    for rung, seg in segs:
        check_decodes_as_the_rungs_own_stream(path, rung, seg)
    # (and the rungs really differ: rung 2, at half resolution, has about a quarter of rung 0's Gaussians)
    low = next(iter_recording(path, start_frame=segs[-1][1][0].frame_index, rung=RUNGS - 1))
    assert 0.15 < len(low.view) / len(segs[-1][1][0].view) < 0.4
    assert segs[0][1][0].header.tile_width == low.header.tile_width == segs[-1][1][0].header.tile_width // 2


@pytest.mark.parametrize("transport", ["ws", "webrtc"])
def test_a_pinned_rung_is_that_rungs_own_stream(ladder_server, transport):
    srv, path = ladder_server
    url = f"{srv.ws}/ws/lad" if transport == "ws" else f"webrtc+{srv.http}/lad"
    with open_live(url, rung=1, timeout=20) as live:
        frames = [live.next_frame(30) for _ in range(GOP + 1)]
    assert {f.rung for f in frames} == {1}
    check_decodes_as_the_rungs_own_stream(path, 1, frames)  # (a joiner starts at a keyframe)


def test_a_rung_the_stream_lacks_is_refused_naming_its_rungs(ladder_server):
    srv, _ = ladder_server
    with pytest.raises(LiveError, match=r"no rung 7 \(it has rungs 0..2\).*4406"):
        with open_live(f"{srv.ws}/ws/lad", rung=7, timeout=10) as live:
            live.next_frame(20)


def test_watch_and_snapshot_print_the_live_figures(ladder_server, tmp_path, capsys):
    from viewer_py.cli import main

    srv, _ = ladder_server
    assert main(["watch", f"{srv.ws}/ws/lad", "--seconds", "3", "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    last = lines[-1]
    assert len(lines) >= 3 and last["frames"] > 0 and last["rungs"] == RUNGS and last["rung"] in range(RUNGS), lines
    assert last["latency_ms"] is not None and last["behind_ms"] is not None and last["reports_sent"] >= 1, last
    assert main(["watch", f"{srv.ws}/ws/lad", "--frames", "2", "--rung", "2"]) == 0
    text = capsys.readouterr().out
    assert "rung 2 of 3 (lowest)" in text and "fps" in text and "latency" in text, text
    out = tmp_path / "s.png"
    assert main(["snapshot", f"{srv.ws}/ws/lad", "--rung", "0", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "rung 0 of 3 (best)" in text and "latency" in text and "behind" in text, text


def _frame(i: int, key: bool, ts: float) -> bytes:
    from viewer_py.format.quantize import Ranges
    from viewer_py.format.records import FrameRecord

    ranges = Ranges((-1.0, 0.0, -1.0), (1.0, 2.0, 1.0), -7.0, -2.0)
    return FrameRecord(i, ts, key, ranges, np.zeros((1, 9), np.float32), b"msb", b"lsb").to_bytes()


def test_the_client_queue_holds_at_most_the_latency_budget_of_media_keeping_headers():
    """30 frames/s, keyframes every 10 frames, nothing taken out: past 300 ms of queued media
    the queue skips to the newest keyframe it holds (its header kept) once it holds one after
    the oldest frame; a joiner's replayed GOP (longer than the budget, all at once) is kept
    whole. The memory bound, holding no newer keyframe, drops the frames and waits for the
    next one. The sound beside
    the frames (docs/AUDIO.md) is never skipped and does not count as media time."""
    from viewer_py.format.records import AudioRecord, StreamHeader, peek
    from viewer_py.transport.ws_client import RecordQueue

    header = StreamHeader(codec="vp9", views=1, tile_width=8, tile_height=8, fps=30.0, gop=10).to_bytes()
    q = RecordQueue(maxsize=90, budget_s=0.3)
    q.put(header)
    for i in range(25):
        if i == 20:
            q.put(header)  # a rung switch: the new rung's header, then its keyframe
        q.put(_frame(i, i % 10 == 0, 100 + i / 30))
        q.put(AudioRecord(i, 100 + i / 30, 1, 960, b"\xfc" + bytes([i]) * 20).to_bytes())
        assert q.media_time_s() <= 0.3 + 1e-9
    kept = [peek(d) for d in q.q]
    assert [m.frame_index for m in kept if m.is_audio] == list(range(25)), "sound was skipped with the picture"
    kept = [m for m in kept if not m.is_audio]
    # at frame 10 (past 300 ms since frame 0) it skipped to keyframe 10; at frame 20 (after
    # its header) to keyframe 20
    assert [m.frame_index for m in kept if not m.is_header] == [20, 21, 22, 23, 24]
    assert sum(m.is_header for m in kept) == 2, "a stream header was dropped"
    assert (q.stats.skips, q.stats.late_skips, q.stats.dropped) == (2, 2, 20)
    # a joiner's replay: the header and a GOP of 15 frames (0.47 s of media) at once
    q = RecordQueue(maxsize=90, budget_s=0.3)
    q.put(header)
    for i in range(15):
        q.put(_frame(i, i == 0, 100 + i / 30))
    assert len(q.q) == 16 and q.stats.dropped == 0, "the replayed GOP was dropped"
    # the memory bound without a newer keyframe: the frames go, the next keyframe is waited for
    q = RecordQueue(maxsize=5, budget_s=0)
    for i in range(8):
        q.put(_frame(i, i == 0, 100 + i / 30))
    assert q.waiting_for_keyframe and len(q.q) == 0 and q.stats.dropped == 8
    # 0 (or None): the memory bound alone
    q = RecordQueue(maxsize=90, budget_s=0)
    for i in range(25):
        q.put(_frame(i, i % 10 == 0, 100 + i / 30))
    assert len(q.q) == 25 and q.stats.skips == 0


@pytest.fixture(scope="module")
def fast_server(tmp_path_factory):
    """A 30 frames/s ladder (GOP 10): faster than the slow consumer below takes frames."""
    d = tmp_path_factory.mktemp("live_fast")
    path = write_ladder_recording(d / "fast.t360", frames=60, gop=10, fps=30.0)
    srv = ServerThread(make_config(d, recordings=[path])).start()
    yield srv
    srv.stop()


def watch_slowly(url: str, seconds: float, **kwargs) -> tuple[list[float], object]:
    """Take frames at 10 a second from a 30 frames/s stream for ``seconds``: their latencies
    (capture -> decoded, ms) and the client's stats."""
    import time

    latencies = []
    with open_live(url, rung=2, timeout=20, **kwargs) as live:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            latencies.append(live.next_frame(20).live.latency_ms)
            time.sleep(0.1)  # the deliberately slow consumer: 100 ms of "work" per frame
        assert live.dec.errors == 0, "a frame was decoded without its reference or header"
        return latencies, live.stats


def test_a_slow_consumer_stays_within_the_latency_budget(fast_server):
    """A real server, a consumer at a third of the frame rate: with the default budget (300
    ms) its frames stay near live, skipping to keyframes (counted); without a time budget
    (0) it falls behind by the second, as the 90-frame queue fills."""
    url = f"{fast_server.ws}/ws/fast"
    bounded, stats = watch_slowly(url, 4.0)
    assert stats.skips >= 2 and stats.late_skips == stats.skips and stats.dropped > stats.skips, stats
    late = bounded[len(bounded) // 2:]  # (past the joiner's replayed GOP)
    assert max(late) < 300 + 400, f"latency over the budget: {[round(x) for x in late]}"
    unbounded, stats = watch_slowly(url, 4.0, latency_budget_ms=0)
    assert stats.skips == 0 and max(unbounded[-5:]) > 1500, [round(x) for x in unbounded]
