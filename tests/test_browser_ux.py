"""The browser viewer's interaction, information and playback (docs/BROWSER.md), in headless
Chromium against a real server (tiny profile, VP9: WebCodecs decodes it here):

- mouse: left-drag orbits, right-drag and shift-drag pan, the wheel zooms, a double-click
  re-centres on the Gaussian depth under the pointer, as documented;
- touch (pointerType 'touch' Pointer Events): one finger orbits, pinch zooms, two fingers
  pan, double-tap re-centres;
- keys 1..9 / view buttons snap to the input cameras; a capture then equals the headless
  viewer's `view:I` snapshot of the same frame (PSNR >= 35 dB, PNGs under artifacts/);
- the URL follows the camera: a shared link reopens the same camera (getCamera()), and its
  capture equals `tele360 snapshot --camera FILE.json` of the link's camera JSON;
- the overlay ('i', the Info button) and window.tele360.stats: frame counter rising,
  Gaussian count = the frame's valid count, plausible stage times, bitrate, latency;
- playback: pause stops the frame counter, seek and step show the requested frame (on screen
  and in the overlay), play resumes;
- the stream picker lists the server's two streams and opens the other one;
- stereo renders two views (each half = a capture of that eye's camera);
- quality: ?scale, the DPR cap (1.5 on touch devices), the automatic scale steps down when
  frames are over budget (SwiftShader always is), responsive layout in portrait/landscape.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.support.browser import REPO_ROOT, png_from_data_url, run_js, save_artifact
from tests.support.ux_stream import STREAM, VIEWPORT, open_viewer
from tests.support.viewer_page import (
    FRAMES_TIMEOUT_MS, cam_close, cam_info, canvas_centre, full_state, get_camera, held_capture, hud_fps, no_page_errors,
    project, stats, touch, wait_shown, wait_still,
)
from viewer_py.render.reference import psnr

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]


# ---- mouse ---------------------------------------------------------------------------------
def test_mouse_orbit_pan_zoom_and_double_click(new_page, ux_server):
    page = open_viewer(new_page(), ux_server)
    c0 = cam_info(page)
    assert c0["kind"] == "orbit" and c0["azimuth"] == 0 and c0["elevation"] == 10, c0
    x, y = canvas_centre(page)
    # left-drag: 0.4 deg per px horizontally (dragging right turns the view to the left), 0.3 vertically
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 50, y + 30, steps=5)
    page.mouse.up()
    c1 = cam_info(page)
    assert c1["azimuth"] == pytest.approx(-20, abs=1e-6) and c1["elevation"] == pytest.approx(19, abs=1e-6), c1
    assert c1["distance"] == pytest.approx(c0["distance"]) and c1["target"] == pytest.approx(c0["target"])
    # right-drag pans: the target moves with the drag ("grab"): it is seen 40 px to the right
    cam_before = get_camera(page)
    page.mouse.move(x, y)
    page.mouse.down(button="right")
    page.mouse.move(x + 40, y, steps=4)
    page.mouse.up(button="right")
    c2 = cam_info(page)
    assert c2["azimuth"] == pytest.approx(c1["azimuth"]) and c2["distance"] == pytest.approx(c1["distance"])
    u, v, _ = project(page, get_camera(page), c1["target"])
    w, h = cam_before["width"], cam_before["height"]
    assert u == pytest.approx(w / 2 + 40, abs=0.5) and v == pytest.approx(h / 2, abs=0.5), (u, v)
    # shift + left-drag pans too (vertically here)
    page.keyboard.down("Shift")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x, y - 20, steps=4)
    page.mouse.up()
    page.keyboard.up("Shift")
    u, v, _ = project(page, get_camera(page), c1["target"])
    assert u == pytest.approx(w / 2 + 40, abs=0.5) and v == pytest.approx(h / 2 - 20, abs=0.5), (u, v)
    assert cam_info(page)["elevation"] == pytest.approx(c1["elevation"])
    # wheel: distance x exp(deltaY * 0.0015)
    d = cam_info(page)["distance"]
    page.mouse.move(x, y)
    page.mouse.wheel(0, 100)
    page.wait_for_function(f"() => Math.abs(window.tele360.cameraInfo().distance - {d * math.exp(0.15)}) < 1e-6", timeout=30000)
    page.mouse.wheel(0, -200)
    page.wait_for_function(f"() => Math.abs(window.tele360.cameraInfo().distance - {d * math.exp(-0.15)}) < 1e-6", timeout=30000)
    # double-click on the performer: the orbit target becomes the depth picked there and the
    # camera turns to it (it is now seen at the image centre); the camera stays where it was
    run_js(page, "window.tele360.setCamera('orbit:0,10,3.5');")
    before = get_camera(page)
    perf_u, perf_v, perf_z = project(page, before, [0.0, 1.2, 0.0])  # the chest of the performer
    box = page.locator("#tele360-canvas").bounding_box()
    page.mouse.dblclick(box["x"] + perf_u * box["width"] / w, box["y"] + perf_v * box["height"] / h)
    page.wait_for_function("() => window.tele360.state.lastRecentre", timeout=30000)
    rc = full_state(page)["lastRecentre"]
    assert rc["picked"], rc
    assert 0.5 * perf_z < rc["depth"] < 1.2 * perf_z, (rc, perf_z)  # on the performer's front, not behind
    after = get_camera(page)
    np.testing.assert_allclose(after["center"], before["center"], atol=1e-9)
    u, v, z = project(page, after, rc["point"])
    assert u == pytest.approx(w / 2, abs=0.01) and v == pytest.approx(h / 2, abs=0.01)
    assert cam_info(page)["target"] == pytest.approx(rc["point"])
    # double-click on empty background: re-centre on the performer centre
    page.mouse.dblclick(box["x"] + 3, box["y"] + box["height"] / 2)
    page.wait_for_function("() => window.tele360.state.lastRecentre && !window.tele360.state.lastRecentre.picked", timeout=30000)
    np.testing.assert_allclose(cam_info(page)["target"], [0, 0.9, 0], atol=0.05)
    no_page_errors(page)


# ---- touch ---------------------------------------------------------------------------------
def test_touch_orbit_pinch_pan_double_tap(new_page, ux_server):
    page = open_viewer(new_page(), ux_server)
    assert run_js(page, "return getComputedStyle(document.getElementById('tele360-canvas')).touchAction;") == "none"
    c0 = cam_info(page)
    cx, cy = VIEWPORT[0] / 2, VIEWPORT[1] / 2
    # one finger orbits like the mouse
    touch(page, [["pointerdown", 1, cx, cy], ["pointermove", 1, cx - 25, cy], ["pointermove", 1, cx - 50, cy - 20],
                 ["pointerup", 1, cx - 50, cy - 20]])
    c1 = cam_info(page)
    assert c1["azimuth"] == pytest.approx(20) and c1["elevation"] == pytest.approx(4), c1
    # pinch: fingers from 60 to 120 px apart -> distance halves (zoom in); the midpoint stays
    touch(page, [["pointerdown", 1, cx - 30, cy], ["pointerdown", 2, cx + 30, cy],
                 ["pointermove", 1, cx - 45, cy], ["pointermove", 2, cx + 45, cy],
                 ["pointermove", 1, cx - 60, cy], ["pointermove", 2, cx + 60, cy],
                 ["pointerup", 1, cx - 60, cy], ["pointerup", 2, cx + 60, cy]])
    c2 = cam_info(page)
    assert c2["azimuth"] == pytest.approx(c1["azimuth"]) and c2["elevation"] == pytest.approx(c1["elevation"])
    # each move of one finger changes the distance and the midpoint a little: in all, x 60/120
    assert c2["distance"] == pytest.approx(c1["distance"] * 0.5, rel=1e-6), (c1, c2)
    # a symmetric pinch hardly pans (each finger's half-step pans at a slightly different distance)
    np.testing.assert_allclose(c2["target"], c1["target"], atol=0.02 * c1["distance"])
    # two fingers moving together pan: the target follows them (seen 30 px lower)
    cam = get_camera(page)
    ev = [["pointerdown", 1, cx - 30, cy], ["pointerdown", 2, cx + 30, cy]]
    for k in (1, 2, 3):
        ev += [["pointermove", 1, cx - 30, cy + 10 * k], ["pointermove", 2, cx + 30, cy + 10 * k]]
    ev += [["pointerup", 1, cx - 30, cy + 30], ["pointerup", 2, cx + 30, cy + 30]]
    touch(page, ev)
    c3 = cam_info(page)
    assert c3["distance"] == pytest.approx(c2["distance"], rel=1e-9)
    u, v, _ = project(page, get_camera(page), c2["target"])
    # (each finger's move pans half the midpoint's step, at a distance changed by the
    # momentary finger spread: within a pixel of the 30 px)
    assert u == pytest.approx(cam["width"] / 2, abs=0.5) and v == pytest.approx(cam["height"] / 2 + 30, abs=1.0), (u, v)
    # double-tap re-centres
    run_js(page, "window.tele360.setCamera('orbit:0,10,3.5');")
    before = get_camera(page)
    pu, pv, _ = project(page, before, [0.0, 1.2, 0.0])
    touch(page, [["pointerdown", 1, pu, pv], ["pointerup", 1, pu, pv], ["pointerdown", 1, pu, pv], ["pointerup", 1, pu, pv]])
    page.wait_for_function("() => window.tele360.state.lastRecentre", timeout=30000)
    assert full_state(page)["lastRecentre"]["picked"]
    assert c0["kind"] == "orbit"
    no_page_errors(page)


# ---- views, links and the headless viewer ---------------------------------------------------
def test_snap_to_view_matches_headless_view_snapshot(new_page, ux_server):
    from viewer_py.viewer import snapshot

    page = open_viewer(new_page(), ux_server)
    buttons = page.locator("#tele360-views button")
    assert buttons.count() == 2  # the tiny profile's two input views
    page.click("#tele360-views button[data-view='1']")
    info = cam_info(page)
    assert info["kind"] == "view" and info["view"] == 1
    page.wait_for_function("() => location.search.includes('camera=view:1')", timeout=30000)
    assert page.locator("#tele360-views button[data-view='1']").get_attribute("aria-current") == "true"
    page.keyboard.press("1")  # key 1 = view:0
    assert cam_info(page)["view"] == 0
    page.wait_for_function("() => location.search.includes('camera=view:0')", timeout=30000)
    page.keyboard.press("2")
    assert cam_info(page)["view"] == 1
    frame = 7
    got = held_capture(page, frame, {"width": 64, "height": 64})  # the tile size, as the snapshot's default
    want = snapshot(ux_server.recording, frame=frame, camera="view:1")
    save_artifact("ux_view1_browser.png", got)
    save_artifact("ux_view1_headless.png", want)
    assert got.shape == want.shape == (64, 64, 3)
    assert (want.max(axis=2) > 8).mean() > 0.05
    p = psnr(got, want)
    assert p >= 35.0, f"view:1 capture vs headless snapshot: PSNR {p:.2f} dB (artifacts/ux_view1_*.png)"
    # reset and 'r'
    page.click("#tele360-reset")
    assert cam_info(page)["kind"] == "orbit"
    page.wait_for_function("() => !location.search.includes('camera=')", timeout=30000)
    no_page_errors(page)


def test_shared_link_reopens_the_camera_and_matches_cli_snapshot(new_page, ux_server, tmp_path):
    page = open_viewer(new_page(), ux_server)
    x, y = canvas_centre(page)
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 60, y + 20, steps=6)
    page.mouse.up()
    page.mouse.wheel(0, -120)
    page.wait_for_function("() => location.search.includes('camera=')", timeout=30000)
    cam = get_camera(page)
    # the URL holds the camera JSON (throttled replaceState: the last move is written)
    page.wait_for_function("() => new URLSearchParams(location.search).get('camera') === JSON.stringify(window.tele360.getCamera())",
                           timeout=30000)
    link = run_js(page, "return window.tele360.link();")
    assert link == page.url
    page.click("#tele360-copy-link")
    page.wait_for_function("() => document.getElementById('tele360-link').value.length > 0", timeout=30000)
    assert page.locator("#tele360-link").input_value() == link
    page2 = new_page()
    page2.goto(link)
    wait_shown(page2, 1)
    cam_close(get_camera(page2), cam)  # the same camera (the same canvas size)
    # the link's picture = the CI snapshot of its camera file
    cam_file = tmp_path / "link_camera.json"
    cam_file.write_text(json.dumps(json.loads(run_js(page2, "return new URLSearchParams(location.search).get('camera');"))))
    frame = 5
    got = held_capture(page2, frame)
    out = tmp_path / "snap.png"
    r = subprocess.run([sys.executable, "-m", "tele360", "snapshot", str(ux_server.recording), "--frame", str(frame),
                        "--camera", str(cam_file), "-o", str(out)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    from PIL import Image

    want = np.asarray(Image.open(out).convert("RGB"))
    save_artifact("ux_link_browser.png", got)
    save_artifact("ux_link_cli_snapshot.png", want)
    assert got.shape == want.shape == (VIEWPORT[1], VIEWPORT[0], 3)
    assert (want.max(axis=2) > 8).mean() > 0.03
    p = psnr(got, want)
    assert p >= 35.0, f"link capture vs tele360 snapshot --camera: PSNR {p:.2f} dB (artifacts/ux_link_*.png)"
    # the other accepted forms: base64url JSON and orbit:
    import base64

    b64 = base64.urlsafe_b64encode(json.dumps(cam).encode()).decode().rstrip("=")
    page2.goto(f"{ux_server.http}/view/{STREAM}?camera=b64:{b64}")
    wait_shown(page2, 1)
    cam_close(get_camera(page2), cam)
    no_page_errors(page)
    no_page_errors(page2)


# ---- overlay -------------------------------------------------------------------------------
def test_overlay_numbers(new_page, ux_server):
    from viewer_py.decode.frames import decode_frame

    page = open_viewer(new_page(), ux_server)
    assert page.locator("#tele360-info").is_hidden()
    page.keyboard.press("i")
    assert page.locator("#tele360-info").is_visible()
    assert page.locator("#tele360-info-toggle").get_attribute("aria-pressed") == "true"
    s1 = stats(page)
    # frames flow, and the HUD and the overlay (refreshed every 500 ms: state.stats) show a rate
    page.wait_for_function(f"() => window.tele360.state.stats?.framesShown > {s1['framesShown']} "
                           "&& window.tele360.state.stats.fps > 0", timeout=FRAMES_TIMEOUT_MS)
    s2 = stats(page)
    assert s2["framesShown"] > s1["framesShown"] and s2["fps"] > 0, (s1, s2)
    assert float(page.locator("#tele360-info dd[data-field='fps']").inner_text()) > 0 and hud_fps(page) > 0
    frame = 4
    run_js(page, "await window.tele360.waitForFrame(arg, {hold: true});", frame)
    # the overlay refreshes every 500 ms: wait for a refresh that saw the held frame
    page.wait_for_function(f"() => window.tele360.state.stats?.frameIndex === {frame}", timeout=30000)
    s = stats(page)
    valid = len(decode_frame(ux_server.recording, frame))
    assert s["frameIndex"] == frame and s["gaussians"] == valid, (s["gaussians"], valid)
    assert 0 < s["drawn"] <= valid
    for k in ("receive", "decode", "reassemble", "sort", "draw"):
        assert s["stages"][k] is not None and 0 <= s["stages"][k] < 10_000, (k, s["stages"])
    assert s["stages"]["receive"] < 2000 and 0 < s["latencyMs"] < 20_000, s
    assert s["bitrateBps"] > 10_000 and s["transport"] == "ws" and s["mode"] == "webcodecs"
    assert s["dropped"]["total"] >= 0
    field = lambda f: page.locator(f"#tele360-info dd[data-field='{f}']").inner_text()  # noqa: E731
    assert field("frame").startswith(f"{frame}") and f"{valid:,}" in field("gaussians")
    assert "WebSocket" in field("transport") and "WebCodecs" in field("transport")
    assert "ms" in field("stages") and "ms" in field("gpu") and "ms" in field("latency") and "bit/s" in field("bitrate")
    run_js(page, "window.tele360.release();")
    page.click("#tele360-info-toggle")
    assert page.locator("#tele360-info").is_hidden()
    no_page_errors(page)


# ---- playback ------------------------------------------------------------------------------
def test_playback_pause_seek_step_play(new_page, ux_server):
    page = open_viewer(new_page(), ux_server, "?info=1")
    assert page.locator("#tele360-playback").is_visible()
    try:
        page.click("#tele360-play")  # playing -> pause
        page.wait_for_function("() => window.tele360.state.playback && window.tele360.state.playback.state === 'paused'", timeout=30000)
        n = wait_still(page)  # the frames in flight at the pause are shown
        time.sleep(1.5)  # (an observation window: no frame may come in it)
        assert full_state(page)["framesShown"] == n, "the frame counter went on while paused"
        # seek with the bar
        target = 9
        page.eval_on_selector("#tele360-seek", "(e, v) => { e.value = String(v); e.dispatchEvent(new Event('change')); }", target)
        page.wait_for_function(f"() => window.tele360.state.frameIndex === {target}", timeout=30000)
        page.wait_for_function(f"() => document.querySelector('#tele360-info dd[data-field=frame]').textContent.startsWith('{target} ')",
                               timeout=30000)
        # (the HUD's frame line is refreshed on its own tick, after the info panel's)
        page.wait_for_function(f"() => document.getElementById('tele360-frame').textContent.startsWith('frame {target} ')",
                               timeout=30000)
        page.wait_for_function(f"() => document.getElementById('tele360-playback-label').textContent.startsWith('frame {target} ')",
                               timeout=30000)
        # step: the next frame, still paused
        page.click("#tele360-step")
        page.wait_for_function(f"() => window.tele360.state.frameIndex === {target + 1}", timeout=30000)
        assert full_state(page)["playback"]["state"] == "paused"
        time.sleep(1.0)  # (an observation window: the step shows one frame, no more)
        assert full_state(page)["frameIndex"] == target + 1
        # keyboard: ',' back one frame
        page.keyboard.press(",")
        page.wait_for_function(f"() => window.tele360.state.frameIndex === {target}", timeout=30000)
        # play again: the counter rises
        n = full_state(page)["framesShown"]
        page.keyboard.press(" ")
        page.wait_for_function("() => window.tele360.state.playback.state === 'playing'", timeout=30000)
        wait_shown(page, n + 3)
    finally:
        ux_server.post(f"/api/streams/{STREAM}/control", {"action": "play"})
    no_page_errors(page)


def test_fps_of_a_slow_stream_is_not_zero(new_page, ux_server):
    """A stream slower than the 2 s fps window (here: paused, one step every 2.5 s) still
    reads its rate in the HUD and the overlay, not 0.0, while the frame counter advances."""
    page = open_viewer(new_page(), ux_server, "?info=1")
    try:
        page.click("#tele360-play")  # pause
        page.wait_for_function("() => window.tele360.state.playback && window.tele360.state.playback.state === 'paused'", timeout=30000)
        wait_still(page)  # the frames in flight at the pause are shown
        readings = []
        for _ in range(3):
            n = full_state(page)["framesShown"]
            page.click("#tele360-step")
            t_step = time.monotonic()
            wait_shown(page, n + 1)
            # the HUD and the overlay refresh every 500 ms: wait for a refresh that saw the step's frame
            page.wait_for_function(f"() => window.tele360.state.stats?.framesShown >= {n + 1}", timeout=30000)
            field = float(page.locator("#tele360-info dd[data-field='fps']").inner_text())
            readings.append((stats(page)["fps"], hud_fps(page), field))
            time.sleep(max(0.0, t_step + 2.5 - time.monotonic()))  # the stream's pace: a step every 2.5 s (or slower)
        for fps, hud, field in readings[1:]:  # from the second step on there are two presents 2.5 s apart
            assert 0 < fps < 3 and 0 < hud < 3 and 0 < field < 3, readings
    finally:
        ux_server.post(f"/api/streams/{STREAM}/control", {"action": "play"})
    no_page_errors(page)


# ---- stream picker ---------------------------------------------------------------------------
def test_stream_picker_lists_the_servers_streams(new_page, ux_server):
    page = open_viewer(new_page(), ux_server)
    page.wait_for_function("() => window.tele360.state.streams.length === 2", timeout=30000)
    sel = page.locator("#tele360-streams")
    assert sel.is_visible()
    opts = sel.locator("option").all_inner_texts()
    assert sorted(opts) == sorted([STREAM, "tiny_hevc"]) and sel.input_value() == STREAM
    sel.select_option("tiny_hevc")
    page.wait_for_url("**/view/tiny_hevc**", timeout=30000)
    wait_shown(page, 1)
    assert full_state(page)["stream"] == "tiny_hevc"
    no_page_errors(page)


# ---- stereo --------------------------------------------------------------------------------
def test_stereo_renders_two_views(new_page, ux_server):
    page = open_viewer(new_page(), ux_server)
    run_js(page, "window.tele360.setCamera('orbit:20,10,2.6');")
    page.click("#tele360-stereo")
    assert full_state(page)["stereo"] == {"mode": "parallel", "baseline": 0.064}
    run_js(page, "window.tele360.setStereo('parallel', 0.25);")
    frame = 3
    run_js(page, "await window.tele360.waitForFrame(arg, {hold: true});", frame)
    both = png_from_data_url(run_js(page, "return await window.tele360.capture();"))
    eyes = run_js(page, "return window.tele360.eyeViews();")
    halves = [png_from_data_url(run_js(page, "return await window.tele360.capture({camera: arg, stereo: false});", e["camera"]))
              for e in eyes]
    mono = png_from_data_url(run_js(page, "return await window.tele360.capture({stereo: false});"))
    run_js(page, "window.tele360.release();")
    save_artifact("ux_stereo.png", both)
    w = VIEWPORT[0]
    assert both.shape == (VIEWPORT[1], w, 3) and [e["eye"] for e in eyes] == ["left", "right"]
    assert [e["width"] for e in eyes] == [w // 2, w - w // 2] and eyes[1]["x"] == w // 2
    np.testing.assert_array_equal(both[:, : w // 2], halves[0])
    np.testing.assert_array_equal(both[:, w // 2:], halves[1])
    assert np.abs(halves[0].astype(int) - halves[1].astype(int)).mean() > 0.5  # two different eyes
    # eye centres: +-baseline/2 along the camera's x axis, the centre camera's pose
    c = get_camera(page)
    from viewer_py.render.camera import quat_to_matrix

    x_axis = quat_to_matrix(c["rotation"])[:, 0]
    np.testing.assert_allclose(eyes[0]["camera"]["center"], np.array(c["center"]) - 0.125 * x_axis, atol=1e-9)
    np.testing.assert_allclose(eyes[1]["camera"]["center"], np.array(c["center"]) + 0.125 * x_axis, atol=1e-9)
    assert eyes[0]["camera"]["rotation"] == pytest.approx(c["rotation"])
    assert eyes[0]["camera"]["fov"][1] == pytest.approx(c["fov"][1])
    assert (both.max(axis=2) > 8).mean() > 0.02 and mono.shape == both.shape
    # the on-screen render keeps showing frames in stereo; 'v' turns it off
    n = full_state(page)["framesShown"]
    wait_shown(page, n + 2)
    page.keyboard.press("v")
    assert full_state(page)["stereo"] is None
    no_page_errors(page)


# A hidden tab, as the browser makes one: document.hidden, a visibilitychange event, and no
# animation frames: their callbacks wait (timers still run) until the tab is shown, when
# they all run at its first frame.
HIDDEN_TAB_JS = """
const realRaf = window.requestAnimationFrame.bind(window), realCaf = window.cancelAnimationFrame.bind(window);
const waiting = new Map();
let nextId = 1e9;
window.cancelAnimationFrame = (id) => (waiting.has(id) ? waiting.delete(id) : realCaf(id));
window.__tab = {
  waiting: () => waiting.size,
  hide() {
    Object.defineProperty(document, 'hidden', {configurable: true, get: () => true});
    Object.defineProperty(document, 'visibilityState', {configurable: true, get: () => 'hidden'});
    window.requestAnimationFrame = (cb) => { const id = nextId++; waiting.set(id, cb); return id; };
    document.dispatchEvent(new Event('visibilitychange'));
  },
  show() {
    delete document.hidden;
    delete document.visibilityState;
    window.requestAnimationFrame = realRaf;
    document.dispatchEvent(new Event('visibilitychange'));
    realRaf((t) => { const cbs = [...waiting.values()]; waiting.clear(); for (const cb of cbs) cb(t); });
  },
  // over ms (and on until minFrames animation frames ran, at most 60 s: a busy machine draws
  // few frames): animation frames, auto-orbit ticks, the most auto-orbit ticks pending at once
  count(ms, minFrames = 0) {
    const d = window.tele360.debug, t0 = performance.now(), ticks0 = d.orbitTicks;
    let frames = 0, chains = d.orbitChains;
    return new Promise((resolve) => {
      const step = () => {
        frames++;
        chains = Math.max(chains, d.orbitChains);
        const t = performance.now() - t0;
        if ((t < ms || frames < minFrames) && t < 60000) realRaf(step);
        else resolve({frames, ticks: d.orbitTicks - ticks0, chains});
      };
      realRaf(step);
    });
  },
};
"""


def test_auto_orbit_runs_one_chain_after_the_tab_was_hidden(new_page, ux_server):
    """While the tab is hidden the auto-orbit keeps turning on its timer path without piling
    up animation-frame callbacks; shown again, one chain of ticks runs (not one per timer
    tick that ran while hidden)."""
    page = open_viewer(new_page(), ux_server, shown=1)
    run_js(page, HIDDEN_TAB_JS)
    run_js(page, "window.tele360.setAutoOrbit(true);")
    before = run_js(page, "return await window.__tab.count(600, 5);")
    assert before["frames"] > 3 and before["ticks"] > 0 and before["chains"] == 1, before
    run_js(page, "window.__tab.hide();")
    a0 = cam_info(page)["azimuth"]
    waiting = []
    deadline = time.monotonic() + 30
    # sample the pending callbacks while hidden, at least 6 times 0.2 s apart and until the
    # camera turned 5 degrees (timers run late on a busy machine), at most 30 s
    while len(waiting) < 6 or ((cam_info(page)["azimuth"] - a0) % 360 <= 5 and time.monotonic() < deadline):
        time.sleep(0.2)  # (the sampling interval)
        waiting.append(run_js(page, "return [window.__tab.waiting(), window.tele360.debug.orbitChains];"))
    turned = (cam_info(page)["azimuth"] - a0) % 360
    assert turned > 5, f"the camera did not turn while hidden ({turned} deg)"
    # at most one waiting callback each for the auto-orbit and the render loop
    assert all(w <= 2 and c == 1 for w, c in waiting), waiting
    run_js(page, "window.__tab.show();")
    after = run_js(page, "return await window.__tab.count(1000, 4);")
    # one chain: at most one tick per animation frame (+ a timer tick where a frame came late)
    assert after["chains"] == 1 and 0 < after["ticks"] <= 1.5 * after["frames"] + 3, after
    assert run_js(page, "return window.tele360.setAutoOrbit(false);") is False
    assert run_js(page, "return window.tele360.debug.orbitChains;") == 0
    no_page_errors(page)


# ---- quality and layout ----------------------------------------------------------------------
def test_quality_scale_dpr_cap_and_auto_scale(new_page, ux_server):
    page = open_viewer(new_page(), ux_server, "?scale=0.5")
    q = full_state(page)["quality"]
    assert (q["width"], q["height"]) == (VIEWPORT[0] // 2, VIEWPORT[1] // 2) and q["auto"] is False, q
    assert get_camera(page)["width"] == VIEWPORT[0] // 2
    run_js(page, "window.tele360.setQuality({scale: 1});")
    assert full_state(page)["quality"]["width"] == VIEWPORT[0]
    # a high-DPR touch device: the cap is 1.5 by default
    tab = new_page(viewport=(400, 300), device_scale_factor=3, has_touch=True)
    open_viewer(tab, ux_server, shown=1)
    q = full_state(tab)["quality"]
    assert q["devicePixelRatio"] == 3 and q["dprCap"] == 1.5 and (q["width"], q["height"]) == (600, 450), q
    run_js(tab, "window.tele360.setQuality({dprCap: 1});")
    assert full_state(tab)["quality"]["width"] == 400
    # auto scale: SwiftShader is far over the 33 ms budget, so the scale steps down (x 0.85)
    # (?budget_ms=2: every frame is over budget, whatever the machine)
    page.goto(f"{ux_server.http}/view/{STREAM}?autoscale=1&budget_ms=2")
    wait_shown(page, 1)
    page.wait_for_function("() => window.tele360.state.quality.scale < 1", timeout=60000)
    q = full_state(page)["quality"]
    assert q["auto"] and q["scale"] in (pytest.approx(0.85), pytest.approx(0.85 ** 2)), q
    assert q["width"] == round(VIEWPORT[0] * q["scale"]), q
    page.click("#tele360-settings-toggle")
    assert page.locator("#tele360-settings").is_visible()
    no_page_errors(page)


@pytest.mark.parametrize("viewport", [(390, 700), (700, 390)], ids=["portrait", "landscape"])
def test_layout_portrait_and_landscape(new_page, ux_server, viewport):
    page = open_viewer(new_page(viewport=viewport), ux_server, shown=1)
    box = page.locator("#tele360-canvas").bounding_box()
    assert (box["width"], box["height"]) == viewport  # the canvas fills the page
    q = full_state(page)["quality"]
    assert (q["width"], q["height"]) == viewport
    for sel in ("#tele360-toolbar", "#tele360-hud", "#tele360-playback"):
        b = page.locator(sel).bounding_box()
        assert b and b["x"] >= 0 and b["x"] + b["width"] <= viewport[0] + 0.5 and b["y"] + b["height"] <= viewport[1] + 0.5, (sel, b)
    # every control can be reached without hovering (visible, clickable)
    page.click("#tele360-autoorbit")
    a0 = cam_info(page)["azimuth"]
    page.wait_for_function(f"() => Math.abs(window.tele360.cameraInfo().azimuth - {a0}) > 2", timeout=30000)
    page.keyboard.press("o")
    assert full_state(page)["autoOrbit"] is False
    page.set_viewport_size({"width": viewport[1], "height": viewport[0]})  # rotate the device
    page.wait_for_function(f"() => window.tele360.state.quality.width === {viewport[1]}", timeout=30000)
    no_page_errors(page)
