"""The browser viewer end to end: real server (uvicorn on loopback), headless Chromium.

- the demo page shows a performer within seconds (capture() has many non-background
  pixels) and keeps receiving frames (the frame counter advances);
- a capture of a frame from a given camera matches the headless Python viewer's picture of
  the same frame and camera (PSNR >= 35 dB), on the WebCodecs (VP9) and the server-decoded
  (HEVC) paths; PNGs under artifacts/;
- clear on-screen messages: WebGPU missing, codec missing (-> server-decoded, shown), a
  decoder that claims support and then fails (-> server-decoded), stream missing (then the
  viewer starts when the stream goes live), server gone (retrying; the viewer resumes when
  the server is back);
- the snapshot button and the read-back presentation give a visible picture.

Pages are small (SwiftShader is slow) and the streams use the tiny profile.
"""
from __future__ import annotations

import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.browser import png_from_data_url, run_js, save_artifact
from tests.support.viewer_page import FRAMES_TIMEOUT_MS, hud_fps, message, no_page_errors, notices, state, wait_shown
from viewer_py.render.reference import psnr

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

GOLDEN = Path(__file__).resolve().parent / "golden"

VIEWPORT = (240, 180)


def _server(port: int = 0, **kw):
    from server.config import ServerConfig
    from tests.support.servers import ServerThread

    return ServerThread(ServerConfig(progress=False, **kw), port=port).start()


@pytest.fixture(scope="module")
def rec_server(tmp_path_factory):
    """The golden recordings as looping streams tiny_vp9 and tiny_hevc."""
    srv = _server(demo=False, recordings=[GOLDEN / "tiny_vp9.t360", GOLDEN / "tiny_hevc.t360"],
                  data_dir=tmp_path_factory.mktemp("e2e"))
    yield srv
    srv.stop()


# ---- the demo ------------------------------------------------------------------------------
def test_demo_page_shows_performer_and_keeps_receiving(browser, new_page, tmp_path):
    from tests.support.waiting import wait_for

    srv = _server(demo=True, demo_profile="tiny", demo_frames=30, demo_gop=10, data_dir=tmp_path)
    try:
        # the first start serves the best rung, then the ladder (its viewers reconnect once):
        # watch the ladder, rung 0
        wait_for(lambda: srv.app.state.server.sources["demo"].info.get("ladder") == "ready", timeout=120)
        page = new_page()
        t0 = time.monotonic()
        page.goto(f"{srv.http}/view/demo")
        wait_shown(page, 1)
        first = time.monotonic() - t0
        url = run_js(page, "return await window.tele360.capture();")
        img = png_from_data_url(url)
        assert img.shape[:2] == (VIEWPORT[1], VIEWPORT[0])  # the canvas size
        lit = int((img.max(axis=2) > 8).sum())
        save_artifact("e2e_demo_capture.png", img)
        assert lit > 0.03 * img.shape[0] * img.shape[1], f"only {lit} non-background pixels"
        s1 = state(page)
        page.wait_for_function(f"() => window.tele360.state.framesShown > {s1['framesShown']}", timeout=FRAMES_TIMEOUT_MS)
        s2 = state(page)
        assert s2["framesShown"] > s1["framesShown"], (s1, s2)
        counter = page.locator("#tele360-frame")
        assert int(counter.get_attribute("data-frames-shown")) >= s2["framesShown"] - 2
        assert counter.inner_text().startswith("frame ")
        # the page is one user of <tele360-player> (web/player.js, its `page` mode): the same
        # state and API as window.tele360, its own GPU device, the page's keys and URL
        player = page.evaluate("""(() => { const el = document.querySelector('tele360-player[page]');
            return el && {sameState: el.state === window.tele360.state, sameApi: el.api === window.tele360,
                          embedded: !!el.app.config.embedded, stream: el.app.config.stream}; })()""")
        assert player == {"sameState": True, "sameApi": True, "embedded": False, "stream": "demo"}, player
        assert s2["gaussians"] > 100 and s2["transport"] == "ws"
        assert message(page)["hidden"], message(page)
        assert "WebSocket open" in page.locator("#tele360-status").inner_text()
        # the HUD's fps: the frames presented (the counter advanced, so it is not 0.0)
        page.wait_for_function("() => window.tele360.state.fps > 0", timeout=30000)
        hud = hud_fps(page)
        assert hud > 0, page.locator("#tele360-status").inner_text()
        no_page_errors(page)
        print(f"first frame after {first:.1f} s, mode {s2['mode']}, {hud} fps")
    finally:
        srv.stop()


# ---- the same picture as the Python viewer ------------------------------------------------
@pytest.mark.parametrize("codec,mode", [("vp9", "webcodecs"), ("hevc", "server-decoded")])
def test_capture_matches_python_viewer(new_page, rec_server, codec, mode):
    from viewer_py.decode.frames import decode_frame
    from viewer_py.render.camera import Camera
    from viewer_py.render.gl_renderer import SplatRenderer
    from viewer_py.synth.performer import BODY_CENTER

    frame = 2
    cam = Camera.orbit(35, 12, 3.6, BODY_CENTER, math.radians(45), 128, 160)
    with SplatRenderer(cam.width, cam.height) as r:
        want = r.render(decode_frame(GOLDEN / f"tiny_{codec}.t360", frame).gaussians(), cam)
    page = new_page()
    page.goto(f"{rec_server.http}/view/tiny_{codec}")
    wait_shown(page)
    url = run_js(page, """
        await window.tele360.waitForFrame(arg.frame, {hold: true});
        const url = await window.tele360.capture(arg.camera);
        window.tele360.release();
        return url;
    """, {"frame": frame, "camera": cam.to_json()})
    got = png_from_data_url(url)
    assert state(page)["mode"] == mode
    save_artifact(f"e2e_{codec}_f{frame}_browser.png", got)
    save_artifact(f"e2e_{codec}_f{frame}_python.png", want)
    assert got.shape == want.shape
    p = psnr(got, want)
    assert (want.max(axis=2) > 8).mean() > 0.05  # the camera sees the performer
    assert p >= 35.0, f"{codec}: PSNR {p:.2f} dB < 35 dB (artifacts/e2e_{codec}_f{frame}_*.png)"


def test_camera_api_and_snapshot_button(new_page, rec_server):
    page = new_page()
    page.goto(f"{rec_server.http}/view/tiny_vp9?camera=view:1")
    wait_shown(page)
    cam = run_js(page, "return window.tele360.getCamera();")
    from viewer_py.synth.performer import SyntheticPerformer

    want = SyntheticPerformer("tiny").cameras()[1]
    np.testing.assert_allclose(cam["rotation"], want[:4], atol=1e-6)
    np.testing.assert_allclose(cam["center"], want[4:7], atol=1e-6)
    assert (cam["width"], cam["height"]) == (VIEWPORT[0], VIEWPORT[1])
    orbit = run_js(page, "return window.tele360.setCamera('orbit:90,0,4');")
    np.testing.assert_allclose(orbit["center"], [4, 0.9, 0], atol=1e-3)  # azimuth 90 looks from +x
    with page.expect_download() as dl:
        page.click("#tele360-snapshot")
    path = dl.value.path()
    assert dl.value.suggested_filename.startswith("tele360-tiny_vp9-frame") and Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the read-back presentation draws into the page: a screenshot is not blank
    run_js(page, "await window.tele360.waitForFrame(); await window.tele360.waitForFrame();")
    if state(page)["present"] == "readback":
        from PIL import Image
        import io

        shot = np.asarray(Image.open(io.BytesIO(page.locator("#tele360-canvas").screenshot())).convert("RGB"))
        assert (shot.max(axis=2) > 8).mean() > 0.02
    no_page_errors(page)


def test_lost_gpu_device_is_replaced_once(new_page, rec_server):
    """?present=canvas in headless Chromium: the WebGPU canvas present loses the device; the
    viewer makes a new one, draws through the read-back path and keeps showing frames."""
    page = new_page()
    page.goto(f"{rec_server.http}/view/tiny_vp9?present=canvas")
    page.wait_for_function("() => window.tele360?.state?.notices.some((n) => n.kind === 'gpu-recovered')",
                           timeout=60000)
    shown = state(page)["framesShown"]
    wait_shown(page, shown + 3)
    s = state(page)
    assert s["present"] == "readback" and s["message"] is None, s
    assert "device was lost" in notices(page)["gpu-recovered"]
    img = png_from_data_url(run_js(page, "return await window.tele360.capture();"))
    assert (img.max(axis=2) > 8).mean() > 0.02


def test_page_load_makes_no_failed_requests_and_has_a_favicon(new_page, rec_server):
    """Every request of the viewer page succeeds (no /favicon.ico 404): the pages link the
    icon, and /favicon.ico serves it to browsers that ask for it anyway."""
    page = new_page()
    failed = []
    page.on("response", lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    page.on("requestfailed", lambda r: failed.append(f"failed {r.url} {r.failure}"))
    page.goto(f"{rec_server.http}/view/tiny_vp9")
    wait_shown(page, 2)
    assert page.locator("link[rel=icon]").count() == 1
    href = page.locator("link[rel=icon]").get_attribute("href")
    icon = page.request.get(f"{rec_server.http}{href}")
    assert icon.status == 200 and icon.headers["content-type"].startswith("image/svg+xml"), (href, icon.status, icon.headers)
    assert b"<svg" in icon.body()
    ico = page.request.get(f"{rec_server.http}/favicon.ico")
    assert ico.status == 200 and ico.body() == icon.body()
    page.goto(f"{rec_server.http}/")  # the stream list links it too
    assert page.locator("link[rel=icon]").get_attribute("href") == href
    assert not failed, failed


# ---- clear messages -------------------------------------------------------------------------
def test_webgpu_missing_message(new_page, rec_server):
    page = new_page(init_script="delete Navigator.prototype.gpu; delete navigator.gpu;")
    page.goto(f"{rec_server.http}/view/tiny_vp9")
    page.wait_for_function("() => window.tele360?.state?.message", timeout=30000)
    m = message(page)
    assert not m["hidden"] and m["kind"] == "webgpu-missing", m
    assert "WebGPU" in m["title"]
    assert "enable-unsafe-webgpu" in m["text"] and "Chrome" in m["text"]  # what to do about it
    assert state(page)["framesShown"] == 0


def test_codec_missing_falls_back_to_server_decoded(new_page, rec_server):
    page = new_page()
    page.goto(f"{rec_server.http}/view/tiny_hevc")
    wait_shown(page, 2)
    s = state(page)
    assert s["mode"] == "server-decoded"
    n = notices(page)
    assert "codec-missing" in n and "HEVC" in n["codec-missing"] and "server-decoded" in n["codec-missing"], n
    assert page.locator("#tele360-mode").get_attribute("data-mode") == "server-decoded"
    assert message(page)["hidden"]
    no_page_errors(page)


def test_decoder_that_claims_support_then_fails_falls_back(new_page, rec_server):
    """isConfigSupported says yes, the trial decode fails: server-decoded, said on screen."""
    script = """
      if (window.VideoDecoder) {
        VideoDecoder.isConfigSupported = async (config) => ({supported: true, config});
        const orig = VideoDecoder.prototype.configure;
        VideoDecoder.prototype.configure = function (c) {
          // the browser's decoder rejects HEVC asynchronously (error callback)
          return orig.call(this, c);
        };
      }
    """
    page = new_page(init_script=script)
    page.goto(f"{rec_server.http}/view/tiny_hevc?worker=0")
    wait_shown(page, 2)
    assert state(page)["mode"] == "server-decoded"
    n = notices(page)
    assert "codec-missing" in n and "decoder failed" in n["codec-missing"], n


def test_stream_missing_then_goes_live(new_page, rec_server):
    name = f"later{int(time.time() * 1000) % 100000}"
    page = new_page()
    page.goto(f"{rec_server.http}/view/{name}")
    page.wait_for_function("() => window.tele360?.state?.message && window.tele360.state.message.kind === 'stream-missing'",
                           timeout=60000)
    m = message(page)
    assert not m["hidden"] and name in m["title"] and "starts by itself" in m["text"], m
    folder = rec_server.config.recordings_dir
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(GOLDEN / "tiny_vp9.t360", folder / f"{name}.t360")
    status, body = rec_server.post(f"/api/recordings/{name}/open", {})
    assert status == 200, body
    wait_shown(page, 1)
    assert message(page)["hidden"]


def test_codec_without_rendition_is_final_not_retried(new_page, rec_server):
    """?codec= naming a codec the stream has no rendition in: the WebSocket closes with 4406,
    which web/transport/reconnect.js marks final: the page says so and does not retry (the
    WebRTC twin is tests/test_webrtc_renditions_browser.py)."""
    page = new_page()
    page.goto(f"{rec_server.http}/view/tiny_hevc?codec=vp9")  # an HEVC-only stream
    page.wait_for_function("() => window.tele360?.state?.connection === 'failed'", timeout=60000)
    m = message(page)
    assert m["kind"] == "failed" and "codec or rung asked for" in m["title"], m
    assert "stream tiny_hevc has no vp9 rendition (it has hevc)" in m["text"] and "4406" in m["text"], m
    assert page.evaluate("window.tele360.state.reconnects") == 0  # final: not retried
    assert page.evaluate("window.tele360.state.framesShown") == 0


def test_server_gone_then_back(new_page, tmp_path):
    srv = _server(demo=False, recordings=[GOLDEN / "tiny_vp9.t360"], data_dir=tmp_path)
    port = srv.port
    page = new_page()
    page.goto(f"{srv.http}/view/tiny_vp9")
    wait_shown(page, 2)
    srv.stop()
    page.wait_for_function("() => window.tele360.state.message && window.tele360.state.message.kind === 'server-gone'", timeout=30000)
    m = message(page)
    assert not m["hidden"] and "lost" in m["title"] and "Retrying" in m["text"] and "resumes" in m["text"], m
    # (the status flips between "retrying" and "connecting" with each attempt: wait for the former)
    page.wait_for_function("() => document.getElementById('tele360-status').textContent.includes('retrying')",
                           timeout=30000)
    failed = page.evaluate("window.tele360.state.reconnects")
    page.wait_for_function(f"() => window.tele360.state.reconnects >= {failed + 2}", timeout=30000)  # a few failed reconnects (backoff)
    shown = state(page)["framesShown"]
    srv2 = _server(port=port, demo=False, recordings=[GOLDEN / "tiny_vp9.t360"], data_dir=tmp_path)
    try:
        wait_shown(page, shown + 3)
        assert message(page)["hidden"], message(page)
        assert state(page)["connection"] == "open"
        no_page_errors(page)
    finally:
        srv2.stop()


# ---- WebRTC data channel (?transport=webrtc) ---------------------------------------------------
@pytest.mark.serial  # a network namespace (scripts/test.sh)
@pytest.mark.parametrize("codec,mode", [("vp9", "webcodecs"), ("hevc", "server-decoded")])
def test_webrtc_transport_shows_the_same_gaussians(netns_webrtc, codec, mode):
    b, origin = netns_webrtc
    exp = np.load(GOLDEN / f"tiny_{codec}_expected.npz")
    page = b.new_page(viewport=VIEWPORT)
    try:
        page.goto(f"{origin}/view/tiny_{codec}?transport=webrtc")
        wait_shown(page, 3)
        s = state(page)
        assert s["transport"] == "webrtc" and s["mode"] == mode and s["connection"] == "open", s
        out = run_js(page, """
            await window.tele360.waitForFrame(arg, {hold: true});
            const c = await window.tele360.readbackCodes();
            window.tele360.release();
            return {count: c.count, pos: Array.from(c.positions), pixels: Array.from(c.pixels),
                    stats: window.tele360.transportStats()};
        """, 1)
        assert out["count"] == len(exp["f1_view"])
        np.testing.assert_array_equal(np.array(out["pos"], np.uint16).reshape(-1, 3), exp["f1_position"])
        np.testing.assert_array_equal(np.array(out["pixels"], np.uint32), exp["f1_pixel"])
        st = out["stats"]
        assert st["records"] > 3 and st["chunkErrors"] == 0
        assert "WebRTC open" in page.locator("#tele360-status").inner_text()
        no_page_errors(page)
    finally:
        page.context.close()
        b.contexts.remove(page.context)
