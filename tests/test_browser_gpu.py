"""Browser GPU pipeline tests (web/gpu/, shaders/wgsl/): headless Chromium + WebGPU."""
from __future__ import annotations

import numpy as np
import pytest

from tests.browser_support import (  # noqa: F401  (fixtures)
    JS_B64, b64, browser, gpu_page, page, png_from_data_url, run_js, static_server, webgpu_info,
)

pytestmark = pytest.mark.browser


def test_webgpu_adapter_is_swiftshader(gpu_page):
    info = webgpu_info(gpu_page)
    assert info["adapter"] and info["architecture"] == "swiftshader", info


def test_static_server_blobs_and_b64(gpu_page, static_server):
    data = np.arange(1000, dtype=np.uint16)
    path = static_server.add_blob("t.bin", data)
    out = run_js(gpu_page, JS_B64 + """
        const a = new Uint16Array(await (await fetch(arg.path)).arrayBuffer());
        const b = b64ToBytes(arg.b);
        return [a.length, a[999], b.length, b[3]];
    """, {"path": path, "b": b64(bytes([1, 2, 3, 250]))})
    assert out == [1000, 999, 4, 250]


# ---- web/camera.js mirrors viewer_py/render/camera.py ---------------------------------------
def test_camera_js_matches_python(gpu_page):
    import math

    from viewer_py.render.camera import Camera

    cases = [(0, 0, 3, (0, 0.9, 0), 40, 64, 48), (90, 20, 2.5, (0.1, 1, -0.2), 55, 100, 100),
             (-135, -30, 4, (0, 0, 0), 30, 80, 120), (10, 89.9, 3, (0, 0.5, 0), 60, 32, 32)]
    out = run_js(gpu_page, """
        const c = await import('/web/camera.js');
        return arg.map(([az, el, d, t, fy, w, h]) => {
          const cam = c.orbitCamera(az, el, d, t, fy * Math.PI / 180, w, h);
          const back = c.cameraFromJSON(JSON.stringify(c.cameraToJSON(cam)));
          return {cam: c.cameraToJSON(back), view: c.worldToCam(cam), focal: c.focal(cam),
                  q: c.matrixToQuat(c.quatToMatrix([0.3, -0.5, 0.1, 0.8]))};
        });
    """, [list(c) for c in cases])
    for (az, el, d, t, fy, w, h), o in zip(cases, out):
        cam = Camera.orbit(az, el, d, t, math.radians(fy), w, h)
        ref = cam.to_json()
        np.testing.assert_allclose(o["cam"]["rotation"], ref["rotation"], atol=1e-12)
        np.testing.assert_allclose(o["cam"]["center"], ref["center"], atol=1e-12)
        np.testing.assert_allclose(o["cam"]["fov"], ref["fov"], atol=1e-12)
        assert (o["cam"]["width"], o["cam"]["height"]) == (w, h)
        np.testing.assert_allclose(np.array(o["view"]).reshape(4, 4), cam.world_to_cam, atol=1e-12)
        np.testing.assert_allclose(o["focal"], cam.focal, rtol=1e-12)
    from viewer_py.render.camera import matrix_to_quat, quat_to_matrix
    np.testing.assert_allclose(out[0]["q"], matrix_to_quat(quat_to_matrix([0.3, -0.5, 0.1, 0.8])), atol=1e-12)


def test_camera_js_rejects_bad_json(gpu_page):
    errs = run_js(gpu_page, """
        const c = await import('/web/camera.js');
        const bad = [{}, {rotation: [1,0,0], center: [0,0,0], fov: [1,1], width: 4, height: 4},
                     {rotation: [1,0,0,0], center: [0,0,0], fov: [4,1], width: 4, height: 4},
                     {rotation: [1,0,0,0], center: [0,0,NaN], fov: [1,1], width: 4, height: 4},
                     {rotation: [1,0,0,0], center: [0,0,0], fov: [1,1], width: 0, height: 4}];
        return bad.map((b) => { try { c.cameraFromJSON(b); return null; } catch (e) { return e.message; } });
    """)
    assert all(errs), errs
