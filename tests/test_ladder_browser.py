"""The browser viewer of a bitrate ladder (headless Chromium; VP9, which this Chromium decodes
with WebCodecs; tiny profile; a real VP9 ladder recording, tests/support/servers.py):

- the decoder (web/decode/core.js, in its worker) switches rungs mid-stream without losing a
  frame: the old rung's frames still in the decoders come out, and from the switch's keyframe
  the planes are exactly PyAV's decoding of the new rung's own stream;
- the viewer page of a real server, unpinned, is started by the server's rung controller at
  the lowest rung and climbs to rung 0; the first picture at rung 0, held on screen and read
  back from the GPU, has the integer codes, views and pixels of viewer_py's decoding of rung
  0's own stream from that keyframe; the HUD and window.tele360.state show the rung, live and
  the glass-to-glass latency, and the page's reports reach the server;
- ?rung=N pins a rung; a rung the stream lacks is final (4406) with the server's reason;
- a switch from a half-resolution rung (docs/FORMAT.md 5.3: a header of half the tile size)
  to a full one: new decoders, and from the new rung's keyframe its own stream, exactly.
"""
from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from tests.support.browser import JS_B64, b64, run_js
from tests.support.readback import CODES_JS, assert_readback, expected_of, readback_arrays
from tests.support.servers import ServerThread, make_config, write_ladder_recording
from tests.support.waiting import wait_for
from viewer_py.codec.decoder import StreamDecoder
from viewer_py.decode.frames import iter_recording
from viewer_py.format.ladder import rung_header
from viewer_py.format.recording import RecordingReader
from viewer_py.format.records import parse_record, split_ladder

pytestmark = [pytest.mark.serial, pytest.mark.browser, pytest.mark.timeout(420)]  # serial: rung climbs that follow the measured rate

# 4 s at 5 fps (the recording: 40 frames, keyframes at 0 and 20): the controller climbs one
# rung per keyframe, so a viewer gets frames 0-19 at rung 1 and 20-39 at rung 0; a headless
# page that takes seconds to build its first GPU pipeline still shows that GOP.
GOP = 20
RUNGS = 3
VIEWPORT = (200, 150)


@pytest.fixture(scope="module")
def ladder(tmp_path_factory):
    return write_ladder_recording(tmp_path_factory.mktemp("ladder_browser") / "lad.t360", gop=GOP)


@pytest.fixture(scope="module")
def ladder_server(ladder, tmp_path_factory):
    srv = ServerThread(make_config(tmp_path_factory.mktemp("ladder_server"), recordings=[ladder])).start()
    yield srv
    srv.stop()


def new_page(b):
    return b.new_page(viewport=VIEWPORT)


def close_page(b, p):
    p.context.close()
    b.contexts.remove(p.context)


def page_errors(p) -> list[str]:
    return [line for line in p.tele360_log if line.startswith("pageerror")]


# ---- the decoder: a switch in the middle of frames in flight ---------------------------------
JS_SWITCH = JS_B64 + """
const {createDecoder} = await import('/web/decode/decoder.js');
const R = await import('/web/transport/records.js');
const recs = arg.records.map(b64ToBytes);
const out = {planes: [], headers: [], other: []};
let first, done;
const gotFirst = new Promise((r) => { first = r; });
const finished = new Promise((r) => { done = r; });
const dec = createDecoder({useWorker: true, options: {maxLagMs: 60000}, onMessage: (m) => {
  if (m.type === 'planes') {
    out.planes.push({i: m.meta.frameIndex, key: m.meta.keyframe, rung: m.meta.rung, msb: R.crc32(m.msb),
                     lsb: m.lsb.map((p) => R.crc32(p))});
    first();
    if (m.meta.frameIndex === arg.last) done();  // (the last frame pushed: every frame before it is out)
  } else if (m.type === 'header') {
    out.headers.push({rung: m.header.extra.rung, rungSwitch: m.rungSwitch, lsbQp: m.header.lsb_qp});
  } else {
    out.other.push({type: m.type, reason: m.reason || null, detail: m.detail || null});
    if (m.type === 'fallback') { first(); done(); }
  }
}});
// the first header and keyframe, until the probe has passed and a picture came out ...
dec.push(recs[0]);
dec.push(recs[1]);
await Promise.race([gotFirst, new Promise((r) => setTimeout(r, 60000))]);
// ... then the rest at once, as a burst off the network: the new rung's header arrives while
// frames of the old rung are still inside the decoders
for (const r of recs.slice(2)) dec.push(r);
await Promise.race([finished, new Promise((r) => setTimeout(r, 60000))]);
dec.close();
return out;
"""


def _crcs(planes) -> tuple[int, list[int]]:
    return zlib.crc32(planes.msb.tobytes()), [zlib.crc32(planes.lsb[c].tobytes()) for c in range(3)]


def test_a_rung_switch_in_the_decoder_loses_no_frame_and_decodes_the_new_rung(page, ladder):  # noqa: F811
    """Rung 1's header and first GOP, then rung 0's header and its next GOP (what the server
    sends a viewer it moves up at that keyframe): every frame comes out, the first GOP as
    PyAV decodes rung 1, the second as PyAV decodes rung 0 alone from its keyframe."""
    with RecordingReader(ladder) as r:
        header = r.header
        raws = [r.raw_at(i) for i in range(2 * GOP)]
    h1, h0 = rung_header(header, 1), rung_header(header, 0)
    part1 = [split_ladder(x)[1] for x in raws[:GOP]]
    part0 = [split_ladder(x)[0] for x in raws[GOP:]]
    assert parse_record(part0[0])[0].keyframe
    records = [h1.to_bytes(), *part1, h0.to_bytes(), *part0]
    want = []
    for h, part in ((h1, part1), (h0, part0)):  # each rung's own stream, decoded alone
        dec = StreamDecoder(h)
        planes = [p for rec in part for p in dec.decode(parse_record(rec)[0])] + dec.flush()
        want += [(p.record.frame_index, *_crcs(p)) for p in planes]
    assert len(want) == 2 * GOP

    out = run_js(page, JS_SWITCH, {"records": [b64(x) for x in records], "last": 2 * GOP - 1})
    assert not [o for o in out["other"] if o["type"] in ("fallback", "gap", "record-error")], out["other"]
    got = [(p["i"], p["msb"], p["lsb"]) for p in out["planes"]]
    assert [g[0] for g in got] == list(range(2 * GOP)), "a frame was lost at the rung switch"
    assert [p["rung"] for p in out["planes"]] == [1] * GOP + [0] * GOP
    for g, w in zip(got, want):
        assert g == (w[0], w[1], w[2]), f"frame {g[0]}: planes differ from PyAV's decoding of the rung's own stream"
    assert out["headers"] == [{"rung": 1, "rungSwitch": False, "lsbQp": h1.lsb_qp},
                              {"rung": 0, "rungSwitch": True, "lsbQp": h0.lsb_qp}], out["headers"]


@pytest.fixture(scope="module")
def half_ladder(tmp_path_factory):
    return write_ladder_recording(tmp_path_factory.mktemp("half_ladder") / "half.t360", gop=GOP, frames=2 * GOP,
                                  qps=(24, 32, (44, 2)))


def test_a_switch_from_a_half_resolution_rung_decodes_the_new_rungs_own_stream(page, half_ladder):  # noqa: F811
    """Rung 2 (half resolution: 32 x 32 tiles) for a GOP, then rung 1 (64 x 64): the header of
    another size gets new decoders (what was still in the old ones may be lost), and from rung
    1's keyframe on every frame's planes are PyAV's decoding of rung 1's own stream."""
    with RecordingReader(half_ladder) as r:
        header = r.header
        raws = [r.raw_at(i) for i in range(2 * GOP)]
    h2, h1 = rung_header(header, 2), rung_header(header, 1)
    assert (h2.tile_width, h1.tile_width) == (header.tile_width // 2, header.tile_width)
    part2 = [split_ladder(x, n_half=1)[2] for x in raws[:GOP]]
    part1 = [split_ladder(x, n_half=1)[1] for x in raws[GOP:]]
    dec = StreamDecoder(h1)
    want = [(p.record.frame_index, *_crcs(p))
            for p in [p for rec in part1 for p in dec.decode(parse_record(rec)[0])] + dec.flush()]
    records = [h2.to_bytes(), *part2, h1.to_bytes(), *part1]
    out = run_js(page, JS_SWITCH, {"records": [b64(x) for x in records], "last": 2 * GOP - 1})
    assert not [o for o in out["other"] if o["type"] in ("fallback", "record-error")], out["other"]
    got = [(p["i"], p["msb"], p["lsb"]) for p in out["planes"] if p["rung"] == 1]
    assert [g[0] for g in got] == list(range(GOP, 2 * GOP)), "a frame of the new rung was lost"
    for g, w in zip(got, want):
        assert g == (w[0], w[1], w[2]), f"frame {g[0]}: planes differ from PyAV's decoding of rung 1's own stream"
    assert [p["rung"] for p in out["planes"]][0] == 2 and out["headers"][-1]["rung"] == 1, out["headers"]


# ---- the viewer page of a real server ---------------------------------------------------------
JS_HOLD_FIRST_AT_RUNG_0 = """
const t = window.tele360;
const deadline = performance.now() + arg.timeoutMs;
const seen = [];
for (;;) {
  await t.waitForFrame(null, {timeoutMs: arg.timeoutMs});
  seen.push([t.state.frameIndex, t.state.rung]);
  // (resolved at the end of the render tick that showed it: the next one has not run yet)
  if (t.state.rung === 0) { t.hold(); break; }
  if (performance.now() > deadline) throw new Error(`no frame at rung 0 within ${arg.timeoutMs} ms: ${JSON.stringify(seen)}`);
}
const c = await t.readbackCodes();
const s = t.state;
""" + CODES_JS + """
return {seen, frameIndex: s.frameIndex, rung: s.rung, rungs: s.rungs, rungSwitch: s.rungSwitch,
        rungSwitches: s.rungSwitches, ...codesOut(c)};
"""


def _which_picture(ladder, out, k: int, f: int) -> str:
    """For a failure's message: which decoded pictures the browser's colour and opacity codes
    equal (every rung, the frames around the held one, each decoded from its keyframe)."""
    got = readback_arrays(out)
    colors, opacities = got["colors"], got["opacities"]
    hits = []
    for rung in range(RUNGS):
        for w in iter_recording(ladder, start_frame=max(0, k - GOP), stop_frame=min(f + 3, 2 * GOP - 1), rung=rung):
            if len(w) == out["count"]:
                same = [n for n, a, b in (("colour", colors, w.codes.color), ("opacity", opacities, w.codes.opacity))
                        if np.array_equal(a, b)]
                if same:
                    hits.append(f"rung {rung} frame {w.frame_index}: {' and '.join(same)}")
    want = next(x for x in iter_recording(ladder, start_frame=k, stop_frame=f, rung=0) if x.frame_index == f)
    diff = np.flatnonzero((colors != want.codes.color).any(axis=1))
    return (f"they equal: {hits or 'no decoded picture'}; {len(diff)} of {len(colors)} Gaussians differ "
            f"(first {diff[:5].tolist()}, pixels {want.pixel[diff[:5]].tolist()})")


def test_viewer_climbs_to_rung_0_and_shows_rung_0s_own_stream(browser, ladder_server, ladder):  # noqa: F811
    p = new_page(browser)
    try:
        p.goto(f"{ladder_server.http}/view/lad")
        p.wait_for_function("() => window.tele360?.state?.framesShown > 0", timeout=90000)
        out = run_js(p, JS_HOLD_FIRST_AT_RUNG_0, {"timeoutMs": 90000})
        sw = out["rungSwitch"]
        # it decoded a lower rung first (the controller starts a viewer at the lowest rung, 2,
        # and climbs to the best rung the link carries: one step or two), then rung 0 from a
        # keyframe
        assert sw is not None and sw["to"] == 0 and sw["from"] in (1, 2) and sw["keyframe"], out
        k, f = sw["frameIndex"], out["frameIndex"]
        assert k <= f < k + GOP, f"held frame {f} is not in the GOP of the switch at {k}: {out['seen']}"
        assert out["rungs"] == RUNGS and out["rungSwitches"] >= 1
        # the GPU's codes of the first picture at rung 0 = viewer_py decoding rung 0 alone from k
        want = [w for w in iter_recording(ladder, start_frame=k, stop_frame=f, rung=0) if w.frame_index == f]
        assert len(want) == 1
        w = want[0]
        assert_readback(out, expected_of(w), what=f"frame {f} (rung 0 from keyframe {k})",
                        explain=lambda name: f"{_which_picture(ladder, out, k, f)}; seen {out['seen']}")
        low = next(iter_recording(ladder, start_frame=k, stop_frame=f, rung=sw["from"]))
        assert not low.codes.equals(w.codes)  # (the old rung's picture would not have passed)
        p.evaluate("window.tele360.release()")
        # the live figures: state and HUD (refreshed every 500 ms), once it shows frames again
        p.wait_for_function("""() => { const s = window.tele360.state; const hud = document.querySelector('#tele360-status');
            return s.latencyMs !== null && s.behindMs !== null && s.reportsSent >= 2 && !/held/.test(hud.textContent)
                && /live|behind by/.test(hud.textContent) && /rung 0 of 3/.test(hud.textContent); }""", timeout=30000)
        s = p.evaluate("""(() => { const s = window.tele360.state;
            return {latencyMs: s.latencyMs, latencyP95Ms: s.latencyP95Ms, behindMs: s.behindMs, live: s.live,
                    rung: s.rung, rungs: s.rungs,
                    hud: document.querySelector('#tele360-status').textContent}; })()""")
        assert 0 < s["latencyMs"] <= s["latencyP95Ms"] < 30000, s
        assert s["rung"] == 0 and s["rungs"] == RUNGS and "rung 0 of 3 (best)" in s["hud"], s
        # (state and the HUD come from the same refresh)
        js_round = lambda x: math.floor(x + 0.5)  # noqa: E731 (Math.round: halves up; Python's round: to even)
        assert f"latency {js_round(s['latencyMs'])} ms (p95 {js_round(s['latencyP95Ms'])})" in s["hud"], s
        assert (" live" in s["hud"]) == s["live"] and ("behind by" in s["hud"]) != s["live"], s
        def page_report():
            st = ladder_server.get("/api/streams/lad/stats")[1]
            viewers = [v for sess in st.get("sessions", []) for v in sess["viewers"]] + st["viewers"]
            reports = [v["report"] for v in viewers if "fps" in v.get("report", {})]
            return reports[0] if reports else None

        # (fps is reported once the page has presented for a whole fps window since the hold; the
        # server keeps the last report, which can predate the climb: wait for one sent on rung 0)
        r = wait_for(lambda: (lambda r: r if r and r.get("rung") == 0 else None)(page_report()), timeout=30,
                     interval=0.2, what="a report with fps from rung 0 at the server")
        assert r["type"] == "report" and r["fps"] > 0 and r["rung"] == 0 and r["latency_ms"] > 0, r
        assert set(r) <= {"type", "fps", "latency_ms", "latency_p95_ms", "behind_ms", "rung", "dropped", "late"}, r
        assert not page_errors(p), p.tele360_log
    finally:
        close_page(browser, p)


def test_rung_in_the_page_url_pins_it_and_an_unknown_rung_is_final(browser, ladder_server):  # noqa: F811
    p = new_page(browser)
    try:
        p.goto(f"{ladder_server.http}/view/lad?rung=2")
        p.wait_for_function("() => window.tele360?.state?.framesShown >= 3", timeout=90000)
        s = p.evaluate("""(() => { const s = window.tele360.state;
            return {rung: s.rung, pinned: s.rungPinned, switches: s.rungSwitches, ws: window.tele360.config.ws}; })()""")
        assert s["rung"] == 2 and s["pinned"] == 2 and s["switches"] == 0 and "rung=2" in s["ws"], s
    finally:
        close_page(browser, p)
    p = new_page(browser)
    try:
        p.goto(f"{ladder_server.http}/view/lad?rung=9")
        p.wait_for_function("() => window.tele360?.state?.connection === 'failed'", timeout=60000)
        m = p.evaluate("window.tele360.state.message")
        assert m["kind"] == "failed" and "codec or rung asked for" in m["title"], m
        assert "no rung 9 (it has rungs 0..2)" in m["text"] and "4406" in m["text"], m
        assert p.evaluate("window.tele360.state.reconnects") == 0
    finally:
        close_page(browser, p)
