"""The browser viewer's sound (web/app/audio.js, docs/AUDIO.md) in headless Chromium: the demo's
clicks decoded by WebCodecs' AudioDecoder and scheduled in WebAudio, the picture presented on
that clock, the unmute control, a picture skip that costs no sound, and the notice where the
browser has no AudioDecoder. The 60 s measurement is benchmarks/bench_av_sync.py."""
from __future__ import annotations

import pytest

from tests.support.viewer_page import wait_shown

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

VIEWPORT = (240, 180)


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory):
    from server.config import ServerConfig
    from tests.support.servers import ServerThread

    # one rung (no ladder to switch to), VP9 (WebCodecs decodes it here), 36 frames: a foot
    # lands at frames 0 and 18 of each 1.2 s loop
    srv = ServerThread(ServerConfig(progress=False, demo=True, demo_profile="tiny", demo_frames=36, demo_gop=6,
                                    demo_codec="vp9", demo_rungs=[], data_dir=tmp_path_factory.mktemp("av"))).start()
    yield srv
    srv.stop()


PAIRS_JS = """() => {
        const a = window.tele360.audio, frames = a.presented().filter((p) => p.heardAt !== null);
        const out = [];
        for (const e of a.events().slice(1)) {
            let best = null;
            for (const p of frames) if (!best || Math.abs(p.captureTs - e.captureTs) < Math.abs(best.captureTs - e.captureTs)) best = p;
            if (best && Math.abs(best.captureTs - e.captureTs) < 0.5 / 30) out.push(best.presentedAt - e.outAt);
        }
        return out; }"""


def offsets_ms(page, n: int = 2, timeout_ms: int = 120_000) -> list[float]:
    """Presentation of the frame captured with each click minus the click heard, ms, once
    ``n`` clicks have a presented frame (a busy machine drops frames: it may take a while)."""
    page.wait_for_function(f"() => ({PAIRS_JS})().length >= {n}", timeout=timeout_ms)
    return page.evaluate(PAIRS_JS)


def test_the_demo_sound_plays_on_the_pictures_clock_and_survives_a_skip(new_page, demo_server):
    page = new_page()
    page.goto(f"{demo_server.http}/view/demo")
    assert page.evaluate("async () => (await AudioDecoder.isConfigSupported("
                         "{codec: 'opus', sampleRate: 48000, numberOfChannels: 1})).supported")
    wait_shown(page, 1)
    page.wait_for_function("() => window.tele360.audio.stats().running", timeout=60_000)
    # starts muted, with a visible unmute control and a volume slider
    button = page.locator("#tele360-unmute")
    assert button.is_visible() and "Unmute" in button.inner_text() and page.locator("#tele360-volume").is_visible()
    assert page.evaluate("() => window.tele360.audio.stats().muted") is True
    button.click()
    assert page.evaluate("() => window.tele360.audio.stats().muted") is False and "Mute" in button.inner_text()
    page.locator("#tele360-volume").fill("0.5")
    assert page.evaluate("() => window.tele360.audio.stats().volume") == 0.5
    # clicks heard, paired with the frames captured with them: the HUD shows the A/V offset
    got = sorted(offsets_ms(page, 3))
    page.wait_for_function("() => document.getElementById('tele360-status').textContent.includes('A/V ')",
                           timeout=30_000)
    median = got[len(got) // 2]
    assert -125 <= median <= 45, got  # ITU-R BT.1359's window (the 60 s numbers: bench_av_sync.py)
    # a forced picture skip (the decoder waits for the next keyframe): the sound goes on
    skip_at = page.evaluate("() => performance.now()")
    shown = page.evaluate("() => window.tele360.state.framesShown")
    page.evaluate("() => window.tele360.app.session.decoder.gap('test: forced keyframe wait')")
    page.wait_for_function(f"() => window.tele360.state.framesShown > {shown} + 20", timeout=120_000)
    st = page.evaluate("() => window.tele360.audio.stats()")
    # no packet went missing, and the stream's sound has no hole: only a page too busy to
    # decode in time (cause "late": a main-thread stall on this loaded 2-core machine) may
    # leave one, as long as the stall
    holes = [g["ms"] for g in st["gapLog"] if g["at"] >= skip_at and g["cause"] != "late"]
    assert st["missing"] == 0 and max(holes, default=0.0) <= 20.5, st
    assert page.evaluate("() => window.tele360.state.gaps") >= 1


def test_without_webcodecs_audio_the_picture_plays_and_a_notice_says_why(new_page, demo_server):
    page = new_page(init_script="delete window.AudioDecoder;")
    page.goto(f"{demo_server.http}/view/demo")
    notice = page.locator('.tele360-notice[data-kind="audio-missing"]')
    notice.wait_for(timeout=60_000)
    assert "AudioDecoder" in notice.inner_text()
    wait_shown(page, 2)
    assert page.evaluate("() => window.tele360.state.avOffsetMs") is None
