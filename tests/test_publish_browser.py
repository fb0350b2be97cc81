"""A published recording (``tele360 publish``, docs/PUBLISH.md) played in headless Chromium
from real static hosts: Debian's nginx (Range and caching headers on) and ``python -m
http.server`` (no Range support). First frame, a seek to frame 80 showing the same Gaussians
as viewer_py's decoder (the GPU's integer codes, views and pixels), the bytes a seek costs
(nginx's access log: at most 1.5x that GOP's bytes, in one request), the VP9 rendition chosen
where HEVC cannot be decoded, the <tele360-player> element (two on a page share one GPU
device, one of them cross-origin with CORS), and the errors people hit: no Range support,
CORS refused, a truncated file, a damaged file, a manifest of another recording."""
from __future__ import annotations

import json
import shutil

import pytest

from tests.support.browser import run_js
from tests.support.published import encode_take, gop_of, publish, stream_of
from tests.support.readback import CODES_JS, assert_readback, expected_of
from tests.support.static_hosts import Nginx, PythonHttpServer, wait_quiet
from tests.support.viewer_page import FRAMES_TIMEOUT_MS, viewer_report
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]
VIEWPORT = (240, 180)
SEEK_TO = 80


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """site/ranges (the default layout), site/segments, and broken copies of ranges."""
    root = tmp_path_factory.mktemp("static_site")
    take = encode_take(root / "take.t360", frames=90, gop=10)
    manifests = {"ranges": publish(take, root / "ranges"), "segments": publish(take, root / "segments", "--layout", "segments")}
    vp9 = stream_of(manifests["ranges"], "vp9")
    for name in ("trunc", "damaged", "mismatch"):
        shutil.copytree(root / "ranges", root / name)
    f = root / "trunc" / vp9["url"]
    f.write_bytes(f.read_bytes()[:vp9["bytes"] * 6 // 10])  # cut short: an upload that stopped
    f = root / "damaged" / vp9["url"]
    raw = bytearray(f.read_bytes())
    raw[vp9["keyframes"][0]["offset"] + 200] ^= 0xFF  # inside the first GOP's keyframe record
    f.write_bytes(bytes(raw))
    sound = encode_take(root / "snd.t360", frames=60, gop=10, sound=True)  # the demo's soundtrack (docs/AUDIO.md)
    manifests["sound"] = publish(sound, root / "sound")
    other = dict(manifests["ranges"], fps=30.0)  # a manifest that belongs to another recording
    (root / "mismatch" / "manifest.json").write_text(json.dumps(other))
    return root, take, manifests


@pytest.fixture(scope="module")
def nginx(site):
    host = Nginx(site[0])
    yield host
    host.close()


@pytest.fixture(scope="module")
def nginx_cors(site):
    host = Nginx(site[0], cors=True)
    yield host
    host.close()


@pytest.fixture(scope="module")
def http_server(site):
    host = PythonHttpServer(site[0])
    yield host
    host.close()


def open_page(new_page, url):
    page = new_page()
    page.goto(url)
    return page


def wait_first_frame_or_message(page, timeout_ms=FRAMES_TIMEOUT_MS):
    """The first frame on screen, or the player's message (the test then fails with it)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function("() => window.tele360?.state && (window.tele360.state.framesShown >= 1 || window.tele360.state.message)",
                               timeout=timeout_ms)
    except PlaywrightTimeout:
        raise AssertionError(f"no frame and no message in {timeout_ms / 1000:g} s: {viewer_report(page)}") from None
    s = page.evaluate("() => ({message: window.tele360.state.message, rendition: window.tele360.state.rendition})")
    assert not s["message"], f"the player showed a message instead of a frame: {viewer_report(page)}"
    return s


def wait_message(page, timeout_ms=60_000) -> dict:
    page.wait_for_function("() => window.tele360?.state?.message", timeout=timeout_ms)
    shown = page.evaluate("""() => { const m = document.querySelector('#tele360-message');
        return {hidden: m.hidden, title: m.querySelector('h2').textContent, text: m.querySelector('p').textContent}; }""")
    assert not shown["hidden"], "the message is in the state but not on screen"
    assert page.evaluate("() => window.tele360.state.framesShown") == 0
    return shown


JS_SEEK_HOLD_AND_READ = """
const t = window.tele360;
const waiting = t.waitForFrame(arg.frame, {hold: true, timeoutMs: 60000});
await t.playback('seek', arg.frame);
const shown = await waiting;
const c = await t.readbackCodes();
t.release();
""" + CODES_JS + """
return {shown, ...codesOut(c)};
"""


def assert_same_gaussians(out: dict, rec_path, frame: int):
    from viewer_py.decode.frames import decode_frame

    assert out["shown"]["frameIndex"] == frame
    assert_readback(out, expected_of(decode_frame(rec_path, frame)), what=f"frame {frame}")


def recording_rows(rows):
    return [r for r in rows if r["uri"].endswith(".t360")]


def test_nginx_plays_and_seeks_to_frame_80_for_one_gop_of_bytes(new_page, site, nginx):
    root, _, manifests = site
    vp9 = stream_of(manifests["ranges"], "vp9")
    page = open_page(new_page, f"{nginx.url}/ranges/index.html")
    s = wait_first_frame_or_message(page)
    assert s["rendition"] == "vp9"  # no HEVC decoder in this browser: the VP9 rendition, as live
    # start: the header and the first GOP in one Range request
    first = recording_rows(nginx.access())[0]
    assert first["status"] == 206 and first["uri"] == f"/ranges/{vp9['url']}"
    assert first["range"] == f"bytes=0-{vp9['keyframes'][0]['offset'] + vp9['keyframes'][0]['length'] - 1}"
    seen = set()

    def playing():
        seen.add(page.evaluate("() => window.tele360.state.frameIndex"))
        return len(seen) >= 3
    wait_for(playing, timeout=60, what="three frames shown while playing", interval=0.1)
    run_js(page, "await window.tele360.playback('pause');")
    before = len(wait_quiet(nginx))
    out = run_js(page, JS_SEEK_HOLD_AND_READ, {"frame": SEEK_TO})
    assert_same_gaussians(out, root / "ranges" / vp9["url"], SEEK_TO)
    fetched = recording_rows(wait_quiet(nginx)[before:])
    gop = gop_of(vp9, SEEK_TO)
    assert [r["status"] for r in fetched] == [206], fetched  # one request: that GOP only (paused: nothing ahead)
    assert fetched[0]["range"] == f"bytes={gop['offset']}-{gop['offset'] + gop['length'] - 1}"
    assert sum(r["bytes"] for r in fetched) <= 1.5 * gop["length"]
    st = page.evaluate("() => window.tele360.state.playback")
    assert (st["state"], st["frame_index"]) == ("paused", SEEK_TO)
    # step, rate, play again
    run_js(page, "await window.tele360.playback('step');")
    page.wait_for_function(f"() => window.tele360.state.frameIndex === {SEEK_TO + 1}", timeout=30000)
    run_js(page, "await window.tele360.playback('rate', 2); await window.tele360.playback('play');")
    page.wait_for_function("() => window.tele360.state.frameIndex < 20", timeout=60000)  # it looped
    assert page.evaluate("() => window.tele360.state.playback.rate") == 2
    assert not [line for line in page.tele360_log if line.startswith("pageerror")], page.tele360_log


AUDIO_STATE = """() => ({audio: window.tele360.audio.stats(), handed: window.tele360.app.session.transport.stats.audio,
                          frame: window.tele360.state.frameIndex, shown: window.tele360.state.framesShown})"""


def test_the_sound_plays_with_the_picture_and_goes_on_through_a_loop(new_page, site, nginx):
    """A published recording with sound (60 frames at 15 fps, the demo's soundtrack): the
    player hands each frame's audio records to the page's sound (WebCodecs Opus) while it
    plays at rate 1; after the loop back to frame 0 (capture times go back 4 s) the sound
    starts again at once; at rate 2 it is silent and no longer holds the picture."""
    from viewer_py.format.recording import RecordingReader

    root, _, manifests = site
    page = open_page(new_page, f"{nginx.url}/sound/index.html")
    wait_first_frame_or_message(page)
    page.wait_for_function("() => window.tele360.audio.stats().running && window.tele360.audio.stats().decoded >= 20",
                           timeout=60_000)
    page.wait_for_function("() => window.tele360.state.frameIndex >= 45", timeout=60_000)
    before = page.evaluate(AUDIO_STATE)
    page.wait_for_function("() => window.tele360.state.frameIndex < 15", timeout=60_000)  # it looped
    one_pass = sum(1 for _ in RecordingReader(root / "sound" / stream_of(manifests["sound"], "vp9")["url"]).iter_audio())
    page.wait_for_function(f"() => window.tele360.audio.stats().decoded >= {one_pass} + 25 "
                           "&& window.tele360.audio.stats().running", timeout=60_000)
    after = page.evaluate(AUDIO_STATE)
    assert after["audio"]["jumps"] > before["audio"]["jumps"], json.dumps([{k: v for k, v in x["audio"].items() if k != "gapLog"} | {"frame": x["frame"], "handed": x["handed"]} for x in (before, after)])  # re-anchored at the loop
    assert after["audio"]["errors"] == 0 and after["audio"]["missing"] == 0, after
    # rate 2: no sound handed out, and the clock lets go of the picture
    run_js(page, "await window.tele360.playback('rate', 2);")
    page.wait_for_function("() => !window.tele360.audio.stats().running", timeout=30_000)
    quiet = page.evaluate(AUDIO_STATE)
    page.wait_for_function(f"() => window.tele360.state.framesShown >= {quiet['shown']} + 20", timeout=60_000)
    assert page.evaluate(AUDIO_STATE)["handed"] == quiet["handed"]
    assert not [line for line in page.tele360_log if line.startswith("pageerror")], page.tele360_log


def test_python_http_server_plays_the_segments_layout(new_page, site, http_server):
    root, _, manifests = site
    page = open_page(new_page, f"{http_server.url}/segments/index.html")
    wait_first_frame_or_message(page)
    run_js(page, "await window.tele360.playback('pause');")
    out = run_js(page, JS_SEEK_HOLD_AND_READ, {"frame": SEEK_TO})
    assert_same_gaussians(out, root / "segments" / stream_of(manifests["segments"], "vp9")["url"], SEEK_TO)


def test_host_without_range_support_is_named(new_page, site, http_server):
    page = open_page(new_page, f"{http_server.url}/ranges/index.html")
    m = wait_message(page)
    url = f"{http_server.url}/ranges/take.vp9.t360"
    assert m["title"] == "The host does not support Range requests"
    assert url in m["text"] and "206" in m["text"] and "--layout segments" in m["text"]
    assert any(url in line and "no-range" in line for line in page.tele360_log if line.startswith("console.error")), page.tele360_log


@pytest.mark.parametrize("folder,title,words", [
    ("trunc", "The recording file is cut short", ["the manifest says", "upload it again"]),
    ("damaged", "The recording file is damaged", ["checksum", "GOP of frame 0"]),
    ("mismatch", "The manifest does not match the recording", ["fps 15 vs 30", "publish again"]),
])
def test_broken_files_get_a_clear_message(new_page, site, nginx, folder, title, words):
    page = open_page(new_page, f"{nginx.url}/{folder}/index.html")
    m = wait_message(page)
    url = f"{nginx.url}/{folder}/take.vp9.t360"
    assert m["title"] == title and url in m["text"], m
    for w in words:
        assert w in m["text"], m
    assert any(url in line for line in page.tele360_log if line.startswith("console.error: tele360:")), page.tele360_log


def embed_page(host_root, name, players):
    """An HTML page of ours embedding ``players`` (src URLs) with the published player module."""
    tags = "\n".join(f'<div style="width:160px;height:120px"><tele360-player src="{src}" autoplay loop></tele360-player></div>'
                     for src in players)
    (host_root / "embed").mkdir(exist_ok=True)
    (host_root / "embed" / name).write_text(f"""<!doctype html><html><head><meta charset="utf-8">
<script type="module" src="../ranges/player/web/player.js"></script></head><body>{tags}</body></html>""")
    return f"embed/{name}"


def test_two_players_share_one_device_one_of_them_cross_origin(new_page, site, nginx, nginx_cors):
    root = site[0]
    path = embed_page(root, "two.html", [f"{nginx_cors.url}/ranges/manifest.json", "../segments/manifest.json"])
    page = open_page(new_page, f"{nginx.url}/{path}")
    page.wait_for_function("""() => { const ps = [...document.querySelectorAll('tele360-player')];
        return ps.length === 2 && ps.every((p) => p.state && (p.state.framesShown >= 1 || p.state.message)); }""",
                           timeout=FRAMES_TIMEOUT_MS)
    r = page.evaluate("""() => { const [a, b] = document.querySelectorAll('tele360-player');
        return {messages: [a.state.message, b.state.message], same: a.app.gpu.device === b.app.gpu.device,
                transports: [a.state.transport, b.state.transport], api: window.tele360 === a.api,
                sizes: [a.app.canvas.clientWidth, a.app.canvas.clientHeight]}; }""")
    assert r["messages"] == [None, None], r
    assert r["same"] and r["transports"] == ["static", "static"] and r["api"]
    assert r["sizes"] == [160, 120]  # sized to its container
    assert page.evaluate("async () => (await document.querySelector('tele360-player').capture()).startsWith('data:image/png')")


def test_cors_refused_is_named(new_page, site, nginx, nginx_cors):
    path = embed_page(site[0], "cors.html", [f"{nginx.url}/ranges/manifest.json"])  # nginx sends no CORS headers
    page = open_page(new_page, f"{nginx_cors.url}/{path}")
    m = wait_message(page)
    assert m["title"] == "The recording could not be fetched"
    assert f"{nginx.url}/ranges/manifest.json" in m["text"] and "CORS" in m["text"], m


def test_player_pauses_off_screen(new_page, site, nginx):
    path = embed_page(site[0], "tall.html", ["../ranges/manifest.json"])
    page = open_page(new_page, f"{nginx.url}/{path}")
    wait_first_frame_or_message(page)
    page.wait_for_function("() => window.tele360.state.playback?.state === 'playing'", timeout=30000)
    page.evaluate("() => { const d = document.createElement('div'); d.style.height = '5000px'; document.body.prepend(d); }")
    page.wait_for_function("() => window.tele360.state.playback.state === 'paused' && window.tele360.state.offscreen", timeout=30000)
    page.evaluate("() => document.body.firstElementChild.remove()")
    page.wait_for_function("() => window.tele360.state.playback.state === 'playing' && !window.tele360.state.offscreen", timeout=30000)
