"""The browser's side of the sound as a WebRTC audio track (web/transport/webrtc.js
onTrack, web/app/audio.js attachTrack, docs/AUDIO.md "WebRTC viewers"): headless Chromium in
a private network namespace (tests/support/webrtc_netns.py; Chromium offers no loopback
candidates) watching the demo over WebRTC. Its offer has a recvonly audio transceiver, the
server's answer an aiortc Opus track: the page plays it through its gain (muted at first,
the unmute button and the volume work), finds the demo's clicks in it every 0.6 s, and gets
no audio records on the data channel; with ?webrtc_audio=records it gets the records instead.
The server-side track and the Python client: tests/test_webrtc_audio.py."""
from __future__ import annotations

import pytest

from tests.support.viewer_page import wait_shown

pytestmark = [pytest.mark.browser, pytest.mark.serial, pytest.mark.timeout(300)]  # serial: a network namespace

VIEWPORT = (240, 180)


@pytest.fixture(scope="module")
def netns_demo(browser, tmp_path_factory):
    """(Browser, origin): Chromium in a network namespace, a server playing the demo with its
    sound (one rung, VP9, 36 frames: a foot lands at frames 0 and 18 of each 1.2 s loop)."""
    from tests.support.webrtc_netns import chromium_in_netns

    with chromium_in_netns(browser, tmp_path_factory, [], demo=True, demo_profile="tiny", demo_frames=36,
                           demo_gop=6, demo_codec="vp9", demo_rungs=[]) as pair:
        yield pair


def _page(b):
    page = b.new_page(viewport=VIEWPORT)
    return page


def _close(b, page):
    page.context.close()
    b.contexts.remove(page.context)


# A/V offset of the track: each click heard against the presentation of the nearest footfall
# frame (recording frames 0 and 18 of the loop), within 0.3 s (half the footfall period)
PAIRS_JS = """() => {
    const a = window.tele360.audio, feet = a.presented().filter((p) => p.frameIndex % 18 === 0);
    const out = [];
    for (const e of a.events().slice(1)) {
        let best = null;
        for (const p of feet) if (!best || Math.abs(p.presentedAt - e.outAt) < Math.abs(best.presentedAt - e.outAt)) best = p;
        if (best && Math.abs(best.presentedAt - e.outAt) < 300) out.push(best.presentedAt - e.outAt);
    }
    return out; }"""


def test_webrtc_viewer_plays_the_sound_of_an_rtp_audio_track(netns_demo):
    b, origin = netns_demo
    page = _page(b)
    try:
        page.goto(f"{origin}/view/demo?transport=webrtc")
        page.wait_for_function("() => window.tele360?.audio?.stats().path === 'webrtc-track'", timeout=60_000)
        # clicks found in what the track plays, on the context's clock
        page.wait_for_function("() => window.tele360.audio.events().length >= 6", timeout=60_000)
        st = page.evaluate("() => window.tele360.audio.stats()")
        assert st["track"] == "live" and st["packets"] == 0, st  # no audio records beside the track
        out = page.evaluate("() => window.tele360.audio.events().map((e) => e.outAt)")
        gaps = sorted(b_ - a_ for a_, b_ in zip(out, out[1:]))
        # a footfall every 0.6 s (WebRTC's jitter buffer may stretch a little under load)
        assert abs(gaps[len(gaps) // 2] - 600) < 15 and sum(abs(g - 600) < 40 for g in gaps) >= 0.6 * len(gaps), gaps
        # muted at first; the unmute button and the volume act on the track's sound
        button = page.locator("#tele360-unmute")
        assert button.is_visible() and st["muted"] is True
        button.click()
        page.locator("#tele360-volume").fill("0.5")
        assert page.evaluate("() => [window.tele360.audio.stats().muted, window.tele360.app.audio.gain.gain.value]") == [False, 0.5]
        wait_shown(page, 2)
        s = page.evaluate("() => window.tele360.state")
        assert s["transport"] == "webrtc" and s["audioPath"] == "webrtc-track" and s["avOffsetMs"] is None, s
        assert page.evaluate("() => window.tele360.transportStats().audioTracks") == 1
        # the A/V offset the page sees (reported, not asserted: the picture is not held for this sound)
        try:
            page.wait_for_function(f"() => ({PAIRS_JS})().length >= 3", timeout=30_000)
        except Exception:  # noqa: BLE001 - a machine too busy to present footfall frames
            pass
        offsets = sorted(page.evaluate(PAIRS_JS))
        print(f"track A/V offsets (presented - heard, ms): {[round(x) for x in offsets]}; fps {s['fps']}")
    finally:
        _close(b, page)


def test_webrtc_viewer_asking_for_records_gets_the_sound_as_records(netns_demo):
    b, origin = netns_demo
    page = _page(b)
    try:
        page.goto(f"{origin}/view/demo?transport=webrtc&webrtc_audio=records")
        page.wait_for_function("() => window.tele360?.audio?.stats().packets >= 60", timeout=60_000)
        st = page.evaluate("() => window.tele360.audio.stats()")
        assert st["path"] == "records" and st["track"] is None and st["decoded"] > 0, st
        assert page.evaluate("() => window.tele360.transportStats().audioTracks") == 0
    finally:
        _close(b, page)
