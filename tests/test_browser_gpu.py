"""Browser GPU pipeline (web/gpu/, shaders/wgsl/) in headless Chromium + WebGPU (SwiftShader),
one test per pass against its Python mirror:

- web/camera.js  == viewer_py/render/camera.py (orbit, JSON, matrices);
- reassemble.wgsl == viewer_py.format.canvas.unpack_valid (codes, views, pixels, bit-exact;
  fold on and off, random masks, random "lossy" LSB bytes everywhere, odd sizes, strides),
  server-decoded path == reassemble_decoded, floats == quantize.dequantize (float32);
- sort.wgsl == numpy's stable argsort (duplicates, sizes not multiples of a workgroup); the
  CPU sort backend (sort_cpu.js) == the GPU sort element by element (ties, not drawn);
- preprocess.wgsl == viewer_py.render.projection.project (float tolerance), draw order ==
  sort_back_to_front;
- the whole pipeline == viewer_py.render.gl_renderer.SplatRenderer (PSNR >= 35 dB; PNGs
  saved under artifacts/);
- capacity: growth on demand, a cap with a message, the paper-profile plan.

Sizes are tiny: SwiftShader is a CPU rasterizer.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from tests.support.browser import JS_B64, b64, png_from_data_url, run_js, save_artifact, webgpu_info
from viewer_py.codec.decoder import DecodedPlanes
from viewer_py.decode.reassemble import planes_to_decoded_record, reassemble_decoded
from viewer_py.format.canvas import pack, unpack_valid
from viewer_py.format.gaussians import Gaussians
from viewer_py.format.quantize import Codes, Ranges, compute_ranges, dequantize, quantize
from viewer_py.format.records import FrameRecord, StreamHeader
from viewer_py.render.camera import Camera
from viewer_py.render.projection import depth_keys, draw_keys, project, sort_back_to_front
from viewer_py.render.reference import psnr  # (uint8 captures first: peak 255)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

RANGES = Ranges((-1.0, -0.5, -2.0), (1.0, 2.0, 1.5), -6.0, -1.0)


# ---- helpers ------------------------------------------------------------------------------
def rand_codes(rng, m) -> Codes:
    pos = rng.integers(0, 65536, size=(m, 3)).astype(np.uint16)
    pos[:, 0] = rng.integers(256, 65536, size=m)
    return Codes(pos, rng.integers(0, 256, (m, 3)).astype(np.uint8), rng.integers(0, 256, (m, 4)).astype(np.uint8),
                 rng.integers(0, 256, (m, 3)).astype(np.uint8), rng.integers(0, 256, m).astype(np.uint8))


def random_canvases(rng, n, h, w, fold, density=0.4, lossy=True):
    """Canvases of a random mask (view 1 empty when n > 1) with random codes; `lossy`
    overwrites every LSB byte of the valid pixels and of the empty ones with noise (a lossy
    LSB stream can never create or delete a Gaussian: only the MSB X byte decides)."""
    mask = rng.random((n, h, w)) < density
    if n > 1:
        mask[1] = False
    codes = rand_codes(rng, int(mask.sum()))
    msb, lsb = pack(codes, mask, fold)
    planes = np.ascontiguousarray(np.moveaxis(lsb, -1, 0))
    if lossy:
        planes = rng.integers(0, 256, planes.shape).astype(np.uint8)
    return mask, msb, planes


def camera_js(cam: Camera) -> dict:
    return cam.to_json()


JS_GET = "const get = async (p) => new Uint8Array(await (await fetch(p)).arrayBuffer());\n"

# creates `r` (the pipeline) and uploads planes from blobs arg.msb / arg.lsb
JS_PIPELINE_PLANES = JS_GET + """
const {createSplatPipeline} = await import('/web/gpu/pipeline.js');
const r = await createSplatPipeline({views: arg.n, tileWidth: arg.w, tileHeight: arg.h, fold: arg.fold,
    background: arg.bg ?? [0, 0, 0], initialCapacity: arg.initialCapacity, maxGaussians: arg.maxGaussians,
    sortBackend: arg.sortBackend});
const msb = await get(arg.msb), lsb = await get(arg.lsb);
const P = arg.h * 5 * arg.lsbStride;
const stats = await r.setPlanes(msb, [lsb.subarray(0, P), lsb.subarray(P, 2 * P), lsb.subarray(2 * P, 3 * P)],
    {frameIndex: 7, ranges: Float32Array.from(arg.ranges), cameras: new Float32Array(9 * arg.n),
     msbStride: arg.msbStride, lsbStride: arg.lsbStride});
"""

# defines make(opts): a pipeline (createSplatPipeline options `opts`) holding the frame of the
# blobs arg.msb / arg.lsb (planes_args, unpadded rows), frame index 0; and refusal(opts): the
# message createSplatPipeline refuses a 1-view pipeline with `opts` with (null: accepted)
JS_MAKE_PIPELINE = JS_GET + """
const {createSplatPipeline} = await import('/web/gpu/pipeline.js');
const msb = await get(arg.msb), lsb = await get(arg.lsb);
const P = lsb.length / 3;
const make = async (opts = {}) => {
  const r = await createSplatPipeline({views: arg.n, tileWidth: arg.w, tileHeight: arg.h, fold: true, ...opts});
  await r.setPlanes(msb, [lsb.subarray(0, P), lsb.subarray(P, 2 * P), lsb.subarray(2 * P)],
                    {frameIndex: 0, ranges: Float32Array.from(arg.ranges)});
  return r;
};
const refusal = async (opts) => {
  try { (await createSplatPipeline({views: 1, tileWidth: 4, tileHeight: 4, ...opts})).destroy(); return null; }
  catch (e) { return e.message; }
};
"""

JS_CODES_OUT = """
const c = await r.readbackCodes();
const A = (a) => Array.from(a);
return {stats: {count: stats.count, total: stats.total, capped: stats.capped, message: stats.message,
                capacity: stats.capacity, frameIndex: stats.frameIndex},
        positions: A(c.positions), scales: A(c.scales), rotations: A(c.rotations), colors: A(c.colors),
        opacities: A(c.opacities), views: A(c.views), pixels: A(c.pixels), count: c.count};
"""


def planes_args(static_server, tag, msb, planes, n, h, w, fold, ranges=RANGES, msb_stride=None, lsb_stride=None, **kw):
    """Blobs + run_js argument for JS_PIPELINE_PLANES. Strides pad the rows."""
    nw = n * w
    ms, ls = msb_stride or nw, lsb_stride or nw
    msb_p = np.zeros((msb.shape[0], ms), np.uint8)
    msb_p[:, :nw] = msb
    lsb_p = np.full((3, planes.shape[1], ls), 77, np.uint8)  # padding bytes must be ignored
    lsb_p[:, :, :nw] = planes
    return {"msb": static_server.add_blob(f"{tag}_msb.bin", msb_p), "lsb": static_server.add_blob(f"{tag}_lsb.bin", lsb_p),
            "n": n, "h": h, "w": w, "fold": fold, "ranges": ranges.as_array().tolist(),
            "msbStride": ms, "lsbStride": ls, **kw}


def assert_codes_equal(out, view, pixel, codes: Codes, count=None):
    m = len(view) if count is None else count
    assert out["count"] == m
    assert np.array_equal(np.array(out["views"], np.uint8), view[:m])
    assert np.array_equal(np.array(out["pixels"], np.uint32), pixel[:m])
    assert np.array_equal(np.array(out["positions"], np.uint16).reshape(-1, 3), codes.position[:m])
    assert np.array_equal(np.array(out["scales"], np.uint8).reshape(-1, 3), codes.scale[:m])
    assert np.array_equal(np.array(out["rotations"], np.uint8).reshape(-1, 4), codes.rotation[:m])
    assert np.array_equal(np.array(out["colors"], np.uint8).reshape(-1, 3), codes.color[:m])
    assert np.array_equal(np.array(out["opacities"], np.uint8), codes.opacity[:m])


# ---- environment ---------------------------------------------------------------------------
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
    from viewer_py.render.camera import matrix_to_quat, quat_to_matrix

    cases = [(0, 0, 3, (0, 0.9, 0), 40, 64, 48), (90, 20, 2.5, (0.1, 1, -0.2), 55, 100, 100),
             (-135, -30, 4, (0, 0, 0), 30, 80, 120), (10, 89.9, 3, (0, 0.5, 0), 60, 32, 32)]
    out = run_js(gpu_page, """
        const c = await import('/web/camera.js');
        return arg.map(([az, el, d, t, fy, w, h]) => {
          const cam = c.orbitCamera(az, el, d, t, fy * Math.PI / 180, w, h);
          const back = c.cameraFromJSON(JSON.stringify(c.cameraToJSON(cam)));
          const rs = c.resized(cam, 2 * w, h);
          return {cam: c.cameraToJSON(back), view: c.worldToCam(cam), focal: c.focal(cam), resized: rs.fov,
                  q: c.matrixToQuat(c.quatToMatrix([0.3, -0.5, 0.1, 0.8])),
                  px: c.projectPoint(cam, [0.1, 0.7, 0.2])};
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
        np.testing.assert_allclose(o["resized"], cam.resized(2 * w, h).fov, rtol=1e-12)
        g = Gaussians(np.array([[0.1, 0.7, 0.2]], np.float64), np.ones((1, 3)), np.array([[1.0, 0, 0, 0]]),
                      np.ones((1, 3)), np.ones(1))
        p = project(g, cam)
        np.testing.assert_allclose(o["px"][:2], p.means2d[0], rtol=1e-9)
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


# ---- reassembly: planes path ---------------------------------------------------------------
@pytest.mark.parametrize("fold", [True, False])
@pytest.mark.parametrize("n,h,w,density,lossy", [(3, 17, 13, 0.4, True), (2, 64, 64, 0.7, False), (1, 5, 7, 1.0, True)])
def test_reassemble_planes_bit_exact(gpu_page, static_server, fold, n, h, w, density, lossy):
    rng = np.random.default_rng(n * 1000 + h + fold)
    mask, msb, planes = random_canvases(rng, n, h, w, fold, density, lossy)
    view, pixel, codes = unpack_valid(msb, planes, n, fold)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CODES_OUT,
                 planes_args(static_server, f"r{n}{h}{fold}", msb, planes, n, h, w, fold))
    assert out["stats"]["total"] == int(mask.sum()) == len(view)
    assert out["stats"]["frameIndex"] == 7
    assert_codes_equal(out, view, pixel, codes)


def test_reassemble_planes_with_row_strides(gpu_page, static_server):
    """VideoFrame.copyTo may return padded rows: strides > N*W are honoured."""
    rng = np.random.default_rng(5)
    n, h, w = 2, 9, 11
    mask, msb, planes = random_canvases(rng, n, h, w, True)
    view, pixel, codes = unpack_valid(msb, planes, n, True)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CODES_OUT,
                 planes_args(static_server, "strides", msb, planes, n, h, w, True, msb_stride=32, lsb_stride=29))
    assert_codes_equal(out, view, pixel, codes)


def test_reassemble_floats_match_dequantize(gpu_page, static_server):
    rng = np.random.default_rng(11)
    n, h, w = 2, 16, 16
    mask, msb, planes = random_canvases(rng, n, h, w, True, 0.5, lossy=False)
    view, pixel, codes = unpack_valid(msb, planes, n, True)
    pos, sc, rot, col, op = dequantize(codes, RANGES)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + """
        const g = await r.readbackGaussians();
        const A = (a) => Array.from(a);
        return {count: g.count, positions: A(g.positions), scales: A(g.scales), rotations: A(g.rotations),
                colors: A(g.colors), opacities: A(g.opacities)};
    """, planes_args(static_server, "floats", msb, planes, n, h, w, True))
    assert out["count"] == len(view)
    f = lambda k, c: np.array(out[k], np.float32).reshape(-1, c) if c else np.array(out[k], np.float32)  # noqa: E731
    # a fused multiply-add may round once instead of twice: a few ulp of the extent
    np.testing.assert_allclose(f("positions", 3), pos, rtol=0, atol=4e-7 * 4)
    np.testing.assert_allclose(f("scales", 3), sc, rtol=1e-5)  # GPU exp: a few ulp
    np.testing.assert_allclose(f("rotations", 4), rot, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(f("colors", 3), col)
    np.testing.assert_array_equal(f("opacities", 0), op)


# ---- reassembly: server-decoded path ----------------------------------------------------------
def decoded_record(msb, planes, n, h, w, fold):
    header = StreamHeader(codec="hevc", views=n, tile_width=w, tile_height=h, fps=30.0, fold=fold)
    fr = FrameRecord(3, 0.1, True, RANGES, np.zeros((n, 9), np.float32), b"", b"")
    return header, planes_to_decoded_record(DecodedPlanes(fr, msb, planes), header)


JS_PIPELINE_DECODED = JS_GET + """
const {createSplatPipeline} = await import('/web/gpu/pipeline.js');
const r = await createSplatPipeline({views: arg.n, tileWidth: arg.w, tileHeight: arg.h, fold: arg.fold,
    background: arg.bg ?? [0, 0, 0], initialCapacity: arg.initialCapacity});
const stats = await r.setDecoded({count: arg.count, maskBits: await get(arg.mask), planes: await get(arg.planes)},
    {frameIndex: 3, ranges: Float32Array.from(arg.ranges), cameras: new Float32Array(9 * arg.n)});
"""


@pytest.mark.parametrize("fold", [True, False])
def test_reassemble_decoded_equals_planes(gpu_page, static_server, fold):
    rng = np.random.default_rng(21 + fold)
    n, h, w = 3, 19, 10  # N*H*W not a multiple of 8: the bitset's last byte is partial
    mask, msb, planes = random_canvases(rng, n, h, w, fold, 0.45, lossy=True)
    header, rec = decoded_record(msb, planes, n, h, w, fold)
    frame = reassemble_decoded(rec, header)
    view, pixel, codes = unpack_valid(msb, planes, n, fold)
    assert frame.codes.equals(codes)  # the Python paths agree with each other
    args = {"mask": static_server.add_blob(f"mask{fold}.bin", rec.mask_bits),
            "planes": static_server.add_blob(f"planes{fold}.bin", rec.planes),
            "count": rec.count, "n": n, "h": h, "w": w, "fold": fold, "ranges": RANGES.as_array().tolist(),
            "initialCapacity": 16}  # forces a regrowth too
    out = run_js(gpu_page, JS_PIPELINE_DECODED + JS_CODES_OUT, args)
    assert out["stats"]["capacity"] >= rec.count
    assert_codes_equal(out, frame.view, frame.pixel, frame.codes)


def test_decoded_popcount_mismatch_is_refused(gpu_page, static_server):
    rng = np.random.default_rng(3)
    n, h, w = 1, 8, 8
    mask, msb, planes = random_canvases(rng, n, h, w, True, 0.5)
    header, rec = decoded_record(msb, planes, n, h, w, True)
    args = {"mask": static_server.add_blob("pm_mask.bin", rec.mask_bits),
            "planes": static_server.add_blob("pm_planes.bin", rec.planes + b"\0" * 17),
            "count": rec.count + 1, "n": n, "h": h, "w": w, "fold": True, "ranges": RANGES.as_array().tolist()}
    msg = run_js(gpu_page, JS_GET + """
        const {createSplatPipeline} = await import('/web/gpu/pipeline.js');
        const r = await createSplatPipeline({views: arg.n, tileWidth: arg.w, tileHeight: arg.h, fold: true});
        try {
          await r.setDecoded({count: arg.count, maskBits: await get(arg.mask), planes: await get(arg.planes)},
                             {frameIndex: 0, ranges: Float32Array.from(arg.ranges)});
          return null;
        } catch (e) { return e.message; }
    """, args)
    assert msg and "popcount" in msg


def test_empty_decoded_frame_draws_background(gpu_page, static_server):
    n, h, w = 2, 4, 4
    bits = np.packbits(np.zeros(n * h * w, bool), bitorder="little").tobytes()
    cam = Camera.orbit(0, 0, 3, (0, 0, 0), math.radians(40), 8, 6)
    out = run_js(gpu_page, JS_GET + """
        const {createSplatPipeline} = await import('/web/gpu/pipeline.js');
        const r = await createSplatPipeline({views: arg.n, tileWidth: arg.w, tileHeight: arg.h, background: [1, 0.5, 0]});
        const st = await r.setDecoded({count: 0, maskBits: await get(arg.mask), planes: new Uint8Array(0)},
                                      {frameIndex: 0, ranges: Float32Array.from(arg.ranges)});
        return {count: st.count, url: await r.capture(arg.cam)};
    """, {"mask": static_server.add_blob("empty_mask.bin", bits), "n": n, "h": h, "w": w,
          "ranges": RANGES.as_array().tolist(), "cam": cam.to_json()})
    assert out["count"] == 0
    img = png_from_data_url(out["url"])
    assert img.shape == (6, 8, 3) and (img == [255, 128, 0]).all()


# ---- capacity: growth and cap ----------------------------------------------------------------
def test_capacity_grows_then_caps_with_message(gpu_page, static_server):
    rng = np.random.default_rng(8)
    n, h, w = 2, 32, 32
    mask, msb, planes = random_canvases(rng, n, h, w, True, 0.9, lossy=False)
    view, pixel, codes = unpack_valid(msb, planes, n, True)
    m = len(view)
    grown = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CODES_OUT,
                   planes_args(static_server, "grow", msb, planes, n, h, w, True, initialCapacity=10))
    assert grown["stats"]["capacity"] >= m and not grown["stats"]["capped"]
    assert_codes_equal(grown, view, pixel, codes)
    cap = 300
    capped = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CODES_OUT,
                    planes_args(static_server, "cap", msb, planes, n, h, w, True, maxGaussians=cap))
    st = capped["stats"]
    assert st["capped"] and st["total"] == m and st["count"] == cap and "at most" in st["message"]
    assert_codes_equal(capped, view, pixel, codes, count=cap)  # the first `cap` in compaction order


def test_capacity_plan_for_paper_profile(gpu_page):
    out = run_js(gpu_page, """
        const {planCapacity, PAPER_PROFILE} = await import('/web/gpu/device.js');
        const dev = (mib) => ({limits: {maxStorageBufferBindingSize: mib * 2 ** 20, maxBufferSize: mib * 2 ** 20}});
        return [128, 256, 1024].map((m) => planCapacity(dev(m), PAPER_PROFILE))
          .concat([planCapacity(dev(1024), PAPER_PROFILE, {memoryBudget: 64 * 2 ** 20}),
                   planCapacity(dev(64), PAPER_PROFILE)]);
    """)
    small, mid, big, budget, tiny = out
    assert small["pixels"] == 6 * 1024 * 1024
    assert small["fitsTypical"] and not small["fitsWorstCase"] and small["message"]
    assert small["maxGaussians"] == 128 * 2 ** 20 // 64
    assert big["fitsWorstCase"] and not big["message"]
    assert not budget["fitsTypical"] and "budget" in budget["message"]
    assert not tiny["canvasesFit"] and "LSB canvas" in tiny["message"]


# ---- radix sort ---------------------------------------------------------------------------------
@pytest.mark.parametrize("per_thread", [4, 64])  # the GPU default and SwiftShader's (blockConstants)
@pytest.mark.parametrize("n", [1, 1000, 300001, 5000001])  # 1 to 3 levels at either block size
def test_scan_is_exclusive_cumsum(gpu_page, static_server, n, per_thread):
    data = np.random.default_rng(n).integers(0, 17, n).astype(np.uint32)
    out = run_js(gpu_page, """
        const {createDevice} = await import('/web/gpu/device.js');
        const {Scanner} = await import('/web/gpu/scan.js');
        const {createBuffer, readBuffer, STORAGE} = await import('/web/gpu/util.js');
        const {device} = await createDevice();
        const data = new Uint32Array(await (await fetch(arg.data)).arrayBuffer());
        const buf = createBuffer(device, 4 * data.length + 64, STORAGE());
        device.queue.writeBuffer(buf, 0, data);
        const s = await Scanner.create(device, buf, data.length + 16, undefined, arg.per);  // capacity > n
        const enc = device.createCommandEncoder();
        const pass = enc.beginComputePass();
        s.encode(pass, data.length);
        pass.end();
        device.queue.submit([enc.finish()]);
        const v = new Uint32Array(await readBuffer(device, buf, 4 * data.length));
        const want = new Uint32Array(data.length);
        for (let i = 1; i < data.length; i++) want[i] = want[i - 1] + data[i - 1];
        let bad = -1;
        for (let i = 0; i < data.length && bad < 0; i++) if (v[i] !== want[i]) bad = i;
        return {bad, levels: s.levels.length, last: v[data.length - 1]};
    """, {"data": static_server.add_blob(f"scan{n}.bin", data), "per": per_thread})
    assert out["bad"] == -1, f"first wrong element {out['bad']}"
    assert out["last"] == int(data[:-1].sum())


# keys per thread: the GPU default (8) and SwiftShader's (64, constants.js sortConstants), so both
# block sizes sort right whatever adapter runs the tests
@pytest.mark.parametrize("kpt", [8, 64])
@pytest.mark.parametrize("n,kind", [(1, "random"), (2, "random"), (1000, "random"), (1025, "dup"),
                                    (5003, "dup"), (30001, "random"), (3001, "extremes"), (40000, "dup")])
def test_radix_sort_is_stable_argsort(gpu_page, static_server, n, kind, kpt):
    rng = np.random.default_rng(n)
    if kind == "dup":  # few distinct keys differing in several digits: stability matters
        keys = (rng.integers(0, 7, n).astype(np.uint32) * np.uint32(0x10101001)).astype(np.uint32)
    else:
        keys = rng.integers(0, 2 ** 32, n, dtype=np.uint64).astype(np.uint32)
        if kind == "extremes":
            keys[::7] = 0xFFFFFFFF
            keys[::11] = 0
    out = run_js(gpu_page, """
        const {createDevice} = await import('/web/gpu/device.js');
        const {RadixSort} = await import('/web/gpu/sort.js');
        const {readBuffer} = await import('/web/gpu/util.js');
        const {device} = await createDevice();
        const keys = new Uint32Array(await (await fetch(arg.keys)).arrayBuffer());
        const s = await RadixSort.create(device, keys.length + 100, {keysPerThread: arg.kpt});  // capacity > n
        device.queue.writeBuffer(s.keys, 0, keys);
        device.queue.writeBuffer(s.values, 0, Uint32Array.from(keys, (_, i) => i));
        const enc = device.createCommandEncoder();
        s.encode(enc, keys.length);
        device.queue.submit([enc.finish()]);
        const k = new Uint32Array(await readBuffer(device, s.keys, 4 * keys.length));
        const v = new Uint32Array(await readBuffer(device, s.values, 4 * keys.length));
        return {k: Array.from(k), v: Array.from(v)};
    """, {"keys": static_server.add_blob(f"keys{n}{kind}.bin", keys), "kpt": kpt})
    order = np.argsort(keys, kind="stable")
    assert np.array_equal(np.array(out["v"]), order)
    assert np.array_equal(np.array(out["k"], np.uint32), keys[order])


def preprocess_style_keys(static_server, name, d, drawn):
    """Depth keys as the preprocess writes them (depth_keys where drawn, 0 where not) and its
    depth-range buffer [max key, ~min key, 0, 0] as blobs: the {"keys", "range"} arguments of
    JS_KEYS_AND_RANGE."""
    keys = np.where(drawn, depth_keys(d), 0).astype(np.uint32)
    k = keys[drawn]
    rng_buf = np.array([k.max(), ~k.min(), 0, 0] if len(k) else [0, 0, 0, 0], np.uint32)
    return {"keys": static_server.add_blob(f"keys_{name}.bin", keys), "range": static_server.add_blob(f"range_{name}.bin", rng_buf)}


# page side of preprocess_style_keys: `keys` (Uint32Array) and the `range` buffer on `device`
JS_KEYS_AND_RANGE = """
        const {createDevice} = await import('/web/gpu/device.js');
        const {RadixSort} = await import('/web/gpu/sort.js');
        const {createBuffer, readBuffer, STORAGE} = await import('/web/gpu/util.js');
        const {device} = await createDevice();
        const keys = new Uint32Array(await (await fetch(arg.keys)).arrayBuffer());
        const range = createBuffer(device, 16, STORAGE());
        device.queue.writeBuffer(range, 0, new Uint32Array(await (await fetch(arg.range)).arrayBuffer()));
"""


@pytest.mark.parametrize("kpt", [8, 64])
@pytest.mark.parametrize("spread", ["wide", "narrow"])
def test_radix_sort_draw_keys_equal_python_order(gpu_page, static_server, spread, kpt):
    """The draw-order contract (docs/VIEWER.md "Draw order"): the GPU sort of preprocess-style
    input (depth keys at slot n - 1 - j, 0 = not drawn, the drawn range in depth_range) lists
    exactly viewer_py's sort_back_to_front order, ties from the 16-bit quantization included."""
    rng = np.random.default_rng(11 if spread == "wide" else 12)
    n = 40001  # several blocks at either block size
    if spread == "wide":  # 0.3 .. 60: shift > 0, clusters closer than a key step tie
        d = rng.uniform(0.3, 60, n).astype(np.float32)
        d[0:-1:5] = (d[1::5] * np.float32(1 + 2e-7)).astype(np.float32)
    else:  # within 65534 float steps: shift 0, the exact float32 order
        d = (np.float32(2.0) + np.arange(n, dtype=np.float32) * np.float32(2.4e-7))[rng.permutation(n)]
        d[::7] = d[3]
    drawn = rng.random(n) < 0.8
    out = run_js(gpu_page, JS_KEYS_AND_RANGE + """
        const n = keys.length;
        const s = await RadixSort.create(device, n, {depthRange: range, keysPerThread: arg.kpt});
        // preprocess.wgsl's layout: Gaussian j at slot n - 1 - j
        device.queue.writeBuffer(s.keys, 0, keys.slice().reverse());
        device.queue.writeBuffer(s.values, 0, Uint32Array.from(keys, (_, i) => n - 1 - i));
        const enc = device.createCommandEncoder();
        s.encode(enc, n);
        device.queue.submit([enc.finish()]);
        return {passes: s.numPasses, v: Array.from(new Uint32Array(await readBuffer(device, s.values, 4 * n)))};
    """, {**preprocess_style_keys(static_server, f"d{spread}", d, drawn), "kpt": kpt})
    idx = np.nonzero(drawn)[0]
    expect = idx[sort_back_to_front(d[idx])]
    q = draw_keys(d[idx])
    assert out["passes"] == 4
    assert np.array_equal(np.array(out["v"][: len(idx)]), expect)
    assert sorted(out["v"][len(idx):]) == sorted(np.nonzero(~drawn)[0].tolist())  # not drawn: last
    ties = int(len(q) - len(np.unique(q)))
    if spread == "wide":
        assert ties > 1000 and int(len(np.unique(d[idx]))) > len(np.unique(q))  # quantization made ties
    else:
        assert np.array_equal(expect, idx[np.argsort(d[idx], kind="stable")[::-1]])  # exact order


@pytest.mark.parametrize("case", ["wide", "narrow", "one_depth", "none_drawn", "single", "pair"])
def test_cpu_sort_backend_equals_gpu_sort(gpu_page, static_server, case):
    """The two sort backends (sort_backend.js: the GPU radix sort, sort_cpu.js's JS counting
    sort) on the same preprocess-style input give the same drawn order element by element,
    and it is sort_back_to_front's: 16-bit quantization ties, one depth for every splat
    (all tie), nothing drawn (every key 0, the GPU's 65535), one and two keys."""
    rng = np.random.default_rng(21)
    n = {"single": 1, "pair": 2}.get(case, 20011)
    if case == "wide":  # shift > 0 and many ties
        d = rng.uniform(0.3, 60, n).astype(np.float32)
        d[0:-1:3] = (d[1::3] * np.float32(1 + 1e-7)).astype(np.float32)
    elif case == "narrow":  # shift 0: the exact float32 order, with repeats
        d = (np.float32(1.5) + rng.integers(0, 3000, n).astype(np.float32) * np.float32(1.2e-7)).astype(np.float32)
    else:
        d = np.full(n, 2.5, np.float32)
    drawn = rng.random(n) < (0 if case == "none_drawn" else 1 if n <= 2 else 0.7)
    out = run_js(gpu_page, JS_KEYS_AND_RANGE + """
        const {DrawSorter} = await import('/web/gpu/sort_backend.js');
        const modules = await RadixSort.loadModules(device);
        const n = keys.length, out = {};
        for (const backend of ['gpu', 'cpu']) {
          const s = new DrawSorter(device, modules, n + 5, {depthRange: range, backend});
          // preprocess.wgsl's layout: Gaussian j at slot n - 1 - j, value j
          device.queue.writeBuffer(s.keys, 0, keys.slice().reverse());
          device.queue.writeBuffer(s.values, 0, Uint32Array.from(keys, (_, i) => n - 1 - i));
          const enc = device.createCommandEncoder();
          s.encode(enc, n);
          device.queue.submit([enc.finish()]);
          const drawn = await s.finish();
          out[backend] = {async: s.async, drawn, v: Array.from(new Uint32Array(await readBuffer(device, s.values, 4 * n)))};
          s.destroy();
        }
        return out;
    """, preprocess_style_keys(static_server, f"b{case}", d, drawn))
    idx = np.nonzero(drawn)[0]
    expect = idx[sort_back_to_front(d[idx])]
    gpu, cpu = out["gpu"], out["cpu"]
    assert not gpu["async"] and gpu["drawn"] is None and cpu["async"]
    assert cpu["drawn"] == len(idx)
    m = len(idx)  # the draw reads the first `drawn` entries (the CPU sort writes only those)
    assert np.array_equal(np.array(cpu["v"][:m]), np.array(gpu["v"][:m]))
    assert np.array_equal(np.array(cpu["v"][:m]), expect)
    if case == "wide":
        q = draw_keys(d[idx])
        assert len(q) - len(np.unique(q)) > 1000  # quantization made ties
    if case == "one_depth":
        assert np.array_equal(expect, idx[::-1])  # all tie: descending index


# ---- preprocess vs projection.project; draw order vs sort_back_to_front --------------------------
def random_scene_codes(rng, m, ranges: Ranges):
    """Quantized random Gaussians inside `ranges` (positions, log scales spread out)."""
    lo, hi = np.array(ranges.pos_min), np.array(ranges.pos_max)
    pos = lo + (hi - lo) * rng.random((m, 3))
    sc = np.exp(rng.uniform(ranges.log_scale_min, ranges.log_scale_max, (m, 3)))
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return quantize(pos, sc, q, rng.random((m, 3)), rng.uniform(0, 1, m), ranges)


def scene_canvases(rng, n, h, w, density, ranges, fold=True):
    mask = rng.random((n, h, w)) < density
    codes = random_scene_codes(rng, int(mask.sum()), ranges)
    msb, lsb = pack(codes, mask, fold)
    return mask, msb, np.ascontiguousarray(np.moveaxis(lsb, -1, 0))


@pytest.mark.parametrize("backend", ["gpu", "cpu"])  # the sort backends (sort_backend.js)
def test_preprocess_matches_projection(gpu_page, static_server, backend):
    rng = np.random.default_rng(4)
    n, h, w = 2, 24, 24
    ranges = Ranges((-1.2, -0.2, -1.2), (1.2, 2.0, 1.2), -5.5, -2.0)
    mask, msb, planes = scene_canvases(rng, n, h, w, 0.6, ranges)
    view, pixel, codes = unpack_valid(msb, planes, n, True)
    g = Gaussians(*dequantize(codes, ranges))
    # close enough that some Gaussians are behind the near plane or off screen
    cam = Camera.look_at((0.3, 1.0, 1.6), (0, 0.9, 0), fov_y=math.radians(60), width=64, height=48)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + """
        const p = await r.readbackProjected(arg.cam);
        const A = (a) => Array.from(a);
        return {count: p.count, drawn: p.drawn, visible: A(p.visible), means: A(p.means), radii: A(p.radii),
                depths: A(p.depths), conics: A(p.conics), order: A(p.order)};
    """, planes_args(static_server, "pre", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json(),
                   sortBackend=backend))
    proj = project(g, cam)
    keep = proj.valid & (g.opacities >= np.float32(1 / 255))
    vis = np.array(out["visible"], bool)
    assert out["count"] == len(g) and out["drawn"] == int(vis.sum())
    assert 0 < keep.sum() < len(g), "the scene must exercise culling"
    # float32 vs float64 may flip a Gaussian exactly on a culling boundary: allow a handful
    assert (vis != keep).sum() <= max(2, len(g) // 500), np.nonzero(vis != keep)
    both = vis & keep
    means = np.array(out["means"]).reshape(-1, 2)[both]
    conics = np.array(out["conics"]).reshape(-1, 3)[both]
    np.testing.assert_allclose(means, proj.means2d[both], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np.array(out["depths"])[both], proj.depths[both], rtol=1e-5)
    scale = np.abs(proj.conics[both]).max(axis=1, keepdims=True)
    np.testing.assert_allclose(conics / scale, proj.conics[both] / scale, rtol=0, atol=2e-3)
    radii = np.array(out["radii"])[both]
    diff = np.abs(radii - proj.radii[both])
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01  # ceil() of nearly-equal values
    # draw order: sort_back_to_front of the GPU's own float32 depths over the drawn set
    idx = np.nonzero(vis)[0]
    gpu_depths = np.array(out["depths"], np.float32)
    expect = idx[sort_back_to_front(gpu_depths[idx])]
    assert np.array_equal(np.array(out["order"]), expect)
    # the contract (docs/VIEWER.md "Draw order"): draw keys ascending, ties in descending index
    q = draw_keys(gpu_depths[idx])[np.searchsorted(idx, expect)].astype(np.int64)
    assert np.all(np.diff(q) >= 0)
    assert np.all(np.diff(expect)[np.diff(q) == 0] < 0)


def test_sort_backends_draw_the_same_frame(gpu_page, static_server):
    """Both sort backends in one page on the same frame and camera: the same drawn order
    (readbackProjected), the same captured bytes, the same stereo picture on a canvas (two
    views: the CPU sort waits between the views' preprocess and draw), and the same
    pickDepth; 'auto' picks the CPU sort on this CPU adapter (SwiftShader); a bad name is
    refused with a clear error."""
    perf, mask, msb, planes, ranges = _performer_canvases()
    n, h, w = mask.shape
    cam = Camera.orbit(30, 10, 2.8, perf.center(), math.radians(40), 80, 64)
    out = run_js(gpu_page, JS_MAKE_PIPELINE + """
        const half = {...arg.cam, width: 40};
        const res = {};
        for (const backend of ['gpu', 'cpu', undefined]) {
          const canvas = document.createElement('canvas');
          canvas.width = 80; canvas.height = 64;
          const r = await make({canvas, background: [0.2, 0.2, 0.2], sortBackend: backend});
          const p = await r.readbackProjected(arg.cam);
          const cap = await r.capturePixels(arg.cam);
          r.render(arg.cam, {views: [{camera: half, x: 0, width: 40}, {camera: half, x: 40, width: 40}]});
          await r.lastPresented;
          const shown = canvas.getContext('2d').getImageData(0, 0, 80, 64).data;
          const pick = await r.pickDepth(arg.cam, 40, 32);
          res[backend ?? 'auto'] = {backend: r.stats.sortBackend, drawn: p.drawn, order: Array.from(p.order),
                                    rgba: Array.from(cap.rgba), shown: Array.from(shown), pick};
          r.destroy();
        }
        return {...res, bad: await refusal({sortBackend: 'radix'})};
    """, planes_args(static_server, "backends", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json()))
    gpu, cpu, auto = out["gpu"], out["cpu"], out["auto"]
    assert (gpu["backend"], cpu["backend"], auto["backend"]) == ("gpu", "cpu", "cpu")
    assert gpu["drawn"] == cpu["drawn"] > 100
    assert gpu["order"] == cpu["order"] == auto["order"]
    assert gpu["rgba"] == cpu["rgba"]
    assert gpu["shown"] == cpu["shown"] and len(set(gpu["shown"])) > 4  # the performer, both eyes
    assert gpu["pick"] == cpu["pick"] and gpu["pick"] is not None
    assert out["bad"] and "sortBackend" in out["bad"] and "radix" in out["bad"]


def _old_test_pixels(u, v, r, conic, opacity, slack=1e-4):
    """The pixel centres GL's splat.frag keeps (radius square, power <= 0, alpha >= 1/255), in
    float32 with its operation order; alpha's threshold loosened by `slack` (numpy's exp is
    not the adapter's)."""
    f = np.float32
    xs = np.arange(int(np.floor(u - r)) - 1, int(np.ceil(u + r)) + 2)
    ys = np.arange(int(np.floor(v - r)) - 1, int(np.ceil(v + r)) + 2)
    X, Y = np.meshgrid(xs, ys)
    dx = (f(u) - (X.astype(f) + f(0.5))).astype(f)
    dy = (f(v) - (Y.astype(f) + f(0.5))).astype(f)
    a, b, c = (f(t) for t in conic)
    power = (f(-0.5) * ((a * dx * dx) + (c * dy * dy)) - (b * dx) * dy).astype(f)
    alpha = np.minimum(f(0.99), f(opacity) * np.exp(power))
    keep = (np.abs(dx) <= f(r)) & (np.abs(dy) <= f(r)) & (power <= 0) & (alpha >= f(1 / 255) * f(1 - slack))
    return X[keep], Y[keep]


def test_quads_hold_exactly_the_radius_square_and_every_kept_pixel(gpu_page, static_server):
    """render.wgsl has no radius test: preprocess.wgsl quad_edges' rectangle (pixel edges) must
    lie inside the radius square (checked at its end pixels with the fragment shader's own
    float32 |mean - centre|) and hold every pixel GL's shader keeps (brute force around each
    splat, alpha threshold loosened), so both draw the same pixels. Anisotropic, rotated,
    faint and partly off-screen splats."""
    rng = np.random.default_rng(21)
    n, h, w = 2, 24, 24
    ranges = Ranges((-1.2, -0.2, -1.2), (1.2, 2.0, 1.2), -5.0, -1.5)
    mask, msb, planes = scene_canvases(rng, n, h, w, 0.6, ranges)
    cam = Camera.look_at((0.4, 1.1, 2.0), (0, 0.9, 0), fov_y=math.radians(55), width=96, height=72)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + """
        const p = await r.readbackProjected(arg.cam);
        const A = (a) => Array.from(a);
        const away = await r.readbackProjected({...arg.cam, rotation: [1, 0, 0, 0], center: [0, 1, 50]});  // looks along +z, the scene behind
        return {visible: A(p.visible), means: A(p.means), radii: A(p.radii), conics: A(p.conics),
                opacities: A(p.opacities), rects: A(p.rects), bounds: p.bounds, rejected: r.stats.rejected,
                away: {drawn: away.drawn, bounds: away.bounds}};
    """, planes_args(static_server, "quads", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json()))
    assert out["rejected"] == "zero"  # this CPU adapter: the shader returns zeros, no discard
    f = np.float32
    vis = np.array(out["visible"], bool)
    means = np.array(out["means"], f).reshape(-1, 2)
    radii = np.array(out["radii"], f)
    conics = np.array(out["conics"], f).reshape(-1, 3)
    ops = np.array(out["opacities"], f)
    rects = np.array(out["rects"], f).reshape(-1, 4)
    checked = ellipse_bound = 0
    for j in np.nonzero(vis)[0]:
        (u, v), r, (x0, y0, x1, y1) = means[j], radii[j], rects[j]
        assert x0 == np.floor(x0) and y0 == np.floor(y0) and x1 == np.floor(x1) and y1 == np.floor(y1), rects[j]
        assert x1 >= x0 and y1 >= y0, rects[j]
        if r > 60:
            continue  # brute force stays small
        # inside the radius square: the end pixels, by the fragment shader's own expression
        for c, lo, hi in ((u, x0, x1), (v, y0, y1)):
            if hi > lo:
                assert abs(f(c) - (f(lo) + f(0.5))) <= r and abs(f(c) - (f(hi - 1) + f(0.5))) <= r, (j, rects[j], r)
        ellipse_bound += int(x1 - x0 < 2 * r - 1 or y1 - y0 < 2 * r - 1)
        xs, ys = _old_test_pixels(u, v, r, conics[j], ops[j])
        assert ((xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)).all(), (j, rects[j], xs.min(), xs.max(), ys.min(), ys.max())
        checked += 1
    assert checked > 200 and ellipse_bound > 20, (checked, ellipse_bound)  # faint/thin splats clip the quad
    # bounds_pass: the drawn rectangles' bounds, clamped to the image (the composite's area)
    r = np.clip(rects[vis], 0, [cam.width, cam.height, cam.width, cam.height]).astype(np.int64)
    expect = [r[:, 0].min(), r[:, 1].min(), r[:, 2].max(), r[:, 3].max()]
    assert out["bounds"] == expect, (out["bounds"], expect)
    assert 0 < expect[2] - expect[0] <= cam.width and expect[0] == 0  # partly off-screen on the left
    assert out["away"] == {"drawn": 0, "bounds": [0, 0, 0, 0]}, out["away"]


def test_rejected_pixel_modes_draw_the_same_bytes(gpu_page, static_server):
    """'discard' (a GPU's default) and 'zero' (a CPU adapter's: the blend keeps the pixel as it
    was) capture the same bytes, in a frame and on a stereo canvas; 'auto' is 'zero' here; a
    bad name is refused."""
    perf, mask, msb, planes, ranges = _performer_canvases()
    n, h, w = mask.shape
    cam = Camera.orbit(-60, 20, 2.6, perf.center(), math.radians(40), 80, 64)
    out = run_js(gpu_page, JS_MAKE_PIPELINE + """
        const res = {};
        for (const rejected of ['discard', 'zero', undefined]) {
          const r = await make({background: [0.3, 0.1, 0.2], rejected});
          const cap = await r.capturePixels(arg.cam);
          res[rejected ?? 'auto'] = {mode: r.stats.rejected, rgba: Array.from(cap.rgba), accum: Array.from(cap.accum ?? [])};
          r.destroy();
        }
        return {...res, bad: await refusal({rejected: 'skip'})};
    """, planes_args(static_server, "rejected", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json()))
    d, z, a = out["discard"], out["zero"], out["auto"]
    assert (d["mode"], z["mode"], a["mode"]) == ("discard", "zero", "zero")
    assert d["rgba"] == z["rgba"] == a["rgba"] and len(set(d["rgba"])) > 8
    assert d["accum"] == z["accum"]
    assert out["bad"] and "rejected" in out["bad"] and "skip" in out["bad"]


def test_accumulation_clears_what_the_last_frame_drew(gpu_page, static_server):
    """The splat draw clears only its target's dirty rectangle and the new bounds (render.js
    encodeSplats): captures in a row on one pipeline, near (large bounds), far (small), nothing
    in view, then near again, equal those of a fresh pipeline per camera, float for float."""
    perf, mask, msb, planes, ranges = _performer_canvases()
    n, h, w = mask.shape
    near = Camera.orbit(20, 10, 1.6, perf.center(), math.radians(40), 72, 56)
    far = Camera.orbit(-70, 5, 5.0, perf.center(), math.radians(40), 72, 56)
    away = Camera.look_at((0, 1, 40), (0, 1, 80), fov_y=math.radians(40), width=72, height=56)
    cams = [near.to_json(), far.to_json(), away.to_json(), near.to_json()]
    out = run_js(gpu_page, JS_MAKE_PIPELINE + """
        const bg = {background: [0.9, 0.8, 0.7]};
        const shot = async (r, cam) => {
          const c = await r.capturePixels(cam);
          return {rgba: Array.from(c.rgba), accum: Array.from(c.accum), drawn: c.drawn};
        };
        const one = await make(bg);
        const seq = [];
        for (const cam of arg.cams) seq.push(await shot(one, cam));
        one.destroy();
        const fresh = [];
        for (const cam of arg.cams) { const r = await make(bg); fresh.push(await shot(r, cam)); r.destroy(); }
        return {seq, fresh};
    """, planes_args(static_server, "dirty", msb, planes, n, h, w, True, ranges=ranges, cams=cams))
    seq, fresh = out["seq"], out["fresh"]
    assert [s["drawn"] > 0 for s in seq] == [True, True, False, True]
    for i, (a, b) in enumerate(zip(seq, fresh)):
        assert a["accum"] == b["accum"] and a["rgba"] == b["rgba"], f"capture {i} differs from a fresh pipeline's"
    assert seq[0]["rgba"] != seq[1]["rgba"]


# ---- the whole pipeline vs the Python moderngl renderer --------------------------------------
def _python_render(msb, planes, n, fold, ranges, cam, bg):
    from viewer_py.render.gl_renderer import SplatRenderer

    view, pixel, codes = unpack_valid(msb, planes, n, fold)
    g = Gaussians(*dequantize(codes, ranges), view, pixel)
    with SplatRenderer(cam.width, cam.height, background=bg) as r:
        return r.render(g, cam), len(g)


def _performer_canvases(fold=True):
    from viewer_py.synth.performer import SyntheticPerformer

    perf = SyntheticPerformer("tiny")
    maps = perf.frame(0)
    g = Gaussians.from_maps(maps)
    ranges = compute_ranges(g.positions, np.log(g.scales))
    codes = quantize(g.positions, g.scales, g.rotations, g.colors, g.opacities, ranges)
    msb, lsb = pack(codes, maps.mask, fold)
    return perf, maps.mask, msb, np.ascontiguousarray(np.moveaxis(lsb, -1, 0)), ranges


JS_CAPTURE = """
const url = await r.capture(arg.cam, arg.cw, arg.ch);
return {url, count: stats.count, drawn: r.stats.drawn};
"""


@pytest.mark.parametrize("azimuth,elevation,bg", [(30, 10, (0.2, 0.3, 0.4)), (200, -15, (1.0, 1.0, 1.0))])
def test_render_matches_python_renderer(gpu_page, static_server, azimuth, elevation, bg):
    perf, mask, msb, planes, ranges = _performer_canvases()
    n, h, w = mask.shape
    cam = Camera.orbit(azimuth, elevation, 2.8, perf.center(), math.radians(40), 96, 80)
    ref, m = _python_render(msb, planes, n, True, ranges, cam, bg)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CAPTURE,
                 planes_args(static_server, f"perf{azimuth}", msb, planes, n, h, w, True, ranges=ranges,
                             cam=cam.to_json(), bg=list(bg)))
    img = png_from_data_url(out["url"])
    save_artifact(f"browser_gpu_az{azimuth}.png", img)
    save_artifact(f"python_gl_az{azimuth}.png", ref)
    assert out["count"] == m and 0 < out["drawn"] <= m
    assert img.shape == ref.shape
    p = psnr(img, ref)
    print(f"PSNR browser vs Python (az {azimuth}): {p:.1f} dB, max abs diff {np.abs(img.astype(int) - ref).max()}")
    assert p >= 35, p
    assert (img != np.array(bg) * 255).any(axis=2).mean() > 0.05  # the performer is in the picture


def test_render_random_scene_and_resized_capture(gpu_page, static_server):
    """Overlapping anisotropic splats, some behind the camera; capture at another size than
    the camera's (fov_y kept, as Camera.resized)."""
    rng = np.random.default_rng(9)
    n, h, w = 2, 20, 20
    ranges = Ranges((-1.0, 0.0, -1.0), (1.0, 2.0, 1.0), -4.5, -2.0)
    mask, msb, planes = scene_canvases(rng, n, h, w, 0.8, ranges, fold=False)
    cam = Camera.orbit(60, 25, 2.2, (0, 1, 0), math.radians(50), 64, 64)
    shot = cam.resized(80, 56)
    bg = (0.05, 0.05, 0.1)
    ref, _ = _python_render(msb, planes, n, False, ranges, shot, bg)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CAPTURE,
                 planes_args(static_server, "rand", msb, planes, n, h, w, False, ranges=ranges, cam=cam.to_json(),
                             cw=80, ch=56, bg=list(bg)))
    img = png_from_data_url(out["url"])
    save_artifact("browser_gpu_random.png", img)
    save_artifact("python_gl_random.png", ref)
    assert img.shape == (56, 80, 3)
    p = psnr(img, ref)
    print(f"PSNR browser vs Python (random scene): {p:.1f} dB")
    assert p >= 35, p


def test_decoded_path_renders_the_same_picture(gpu_page, static_server):
    perf, mask, msb, planes, ranges = _performer_canvases(fold=True)
    n, h, w = mask.shape
    header = StreamHeader(codec="hevc", views=n, tile_width=w, tile_height=h, fps=30.0, fold=True)
    fr = FrameRecord(0, 0.0, True, ranges, np.zeros((n, 9), np.float32), b"", b"")
    rec = planes_to_decoded_record(DecodedPlanes(fr, msb, planes), header)
    cam = Camera.orbit(-40, 5, 2.8, perf.center(), math.radians(40), 64, 64)
    args = planes_args(static_server, "dp", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json())
    args.update(mask=static_server.add_blob("dp_mask.bin", rec.mask_bits),
                planes=static_server.add_blob("dp_planes.bin", rec.planes), count=rec.count)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + """
        const a = await r.capture(arg.cam);
        await r.setDecoded({count: arg.count, maskBits: await get(arg.mask), planes: await get(arg.planes)},
                           {frameIndex: 1, ranges: Float32Array.from(arg.ranges)});
        return {a, b: await r.capture(arg.cam), count: r.stats.count};
    """, args)
    assert out["count"] == rec.count
    assert out["a"] == out["b"]


@pytest.mark.parametrize("backend", ["gpu", "cpu"])
def test_render_to_canvas_and_time_stages(gpu_page, static_server, backend):
    """render() to a canvas: headless Chromium loses the device when a WebGPU canvas texture
    is drawn, so present 'auto' picks the 2D read-back path there; its pixels equal
    capture()'s within one level (GPU vs CPU float->8-bit rounding). timeStages() reports
    every stage. Both sort backends: the CPU one makes render() finish asynchronously, and
    a second render() while the first is in flight is dropped all the same."""
    perf, mask, msb, planes, ranges = _performer_canvases()
    n, h, w = mask.shape
    cam = Camera.orbit(0, 0, 2.8, perf.center(), math.radians(40), 64, 48)
    out = run_js(gpu_page, JS_MAKE_PIPELINE + """
        const canvas = document.createElement('canvas');
        canvas.width = 64; canvas.height = 48;
        document.body.appendChild(canvas);
        const r = await make({canvas, background: [0.1, 0.2, 0.3], sortBackend: arg.sortBackend});
        let times = null;
        const drew = r.render(arg.cam, {onTimes: (x) => { times = x; }});
        const dropped = r.render(arg.cam);  // still reading back the first: dropped
        const presentedAt = await r.lastPresented;
        const t0 = performance.now();  // onTimes runs when the GPU timings are read: wait for it (bounded)
        while (!times && performance.now() - t0 < 30000) await new Promise((res) => setTimeout(res, 20));
        const shown = Array.from(canvas.getContext('2d').getImageData(0, 0, 64, 48).data);
        const cap = await r.capturePixels(arg.cam);
        const t = await r.timeStages(2, arg.cam);
        return {drew, dropped, present: r.stats.present, shown, cap: Array.from(cap.rgba), t, times, presentedAt,
                busy: r.presentBusy, backend: r.stats.sortBackend, drawn: r.stats.drawn, count: r.stats.count};
    """, planes_args(static_server, "canvas", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json(),
                     sortBackend=backend))
    assert out["present"] == "2d" and out["drew"] and not out["dropped"]
    assert out["backend"] == backend and out["t"]["sortBackend"] == backend
    assert out["presentedAt"] is not None and not out["busy"]
    assert out["times"] and out["times"]["sort"] > 0 and out["times"]["draw"] > 0, out["times"]
    gpu = out["t"].get("gpu")  # per-pass timestamps (SwiftShader offers timestamp-query)
    if gpu:
        assert gpu["preprocess"] > 0 and gpu["draw"] > 0 and ("sort" in gpu) == (backend == "gpu"), gpu
    if backend == "cpu":  # the JS sort's parts (wall clock ms; the stage's 'sort' holds them all)
        parts = out["t"]["sortCpu"]
        assert parts["drawn"] == out["drawn"] and all(parts[k] >= 0 for k in ("readback", "sort", "upload")), parts
    assert 0 < out["drawn"] <= out["count"]
    shown, cap = np.array(out["shown"]), np.array(out["cap"])
    assert np.abs(shown - cap).max() <= 1 and (cap != np.tile([26, 51, 77, 255], 64 * 48)).any()
    t = out["t"]
    for k in ("reassemble", "preprocess", "sort", "draw", "frame"):
        assert t[k] > 0, t
    print("stage times (ms/frame, SwiftShader):", {k: round(t[k], 2) for k in ("reassemble", "preprocess", "sort", "draw", "frame")})
    errors = [m for m in gpu_page.tele360_log if "error" in m.lower() and "404" not in m]
    assert not errors, errors


def test_render_real_3dgs_scene_matches_python(gpu_page, static_server, test_assets):
    """A real trained scene (tests/assets/donut_3dgs.ply, 45,624 Gaussians) packed into
    one 256 x 192 map, quantized, reassembled and drawn by both viewers."""
    from viewer_py.format.ply import read_ply

    g = read_ply(test_assets / "donut_3dgs.ply")
    n, h, w = 1, 192, 256
    mask = np.zeros(n * h * w, bool)
    mask[: len(g)] = True
    mask = mask.reshape(n, h, w)
    ranges = compute_ranges(g.positions, np.log(g.scales))
    codes = quantize(g.positions, g.scales, g.rotations, g.colors, g.opacities, ranges)
    msb, lsb = pack(codes, mask, True)
    planes = np.ascontiguousarray(np.moveaxis(lsb, -1, 0))
    center = (g.positions.min(0) + g.positions.max(0)) / 2
    cam = Camera.look_at(center + np.array([0.05, -0.25, 0.2]), center, up=(0, 0, 1), fov_y=math.radians(45),
                         width=128, height=128)
    bg = (1.0, 1.0, 1.0)
    ref, m = _python_render(msb, planes, n, True, ranges, cam, bg)
    out = run_js(gpu_page, JS_PIPELINE_PLANES + JS_CAPTURE,
                 planes_args(static_server, "donut", msb, planes, n, h, w, True, ranges=ranges, cam=cam.to_json(),
                             bg=list(bg)))
    img = png_from_data_url(out["url"])
    save_artifact("browser_gpu_donut.png", img)
    save_artifact("python_gl_donut.png", ref)
    assert out["count"] == m == len(g)
    p = psnr(img, ref)
    print(f"PSNR browser vs Python (donut, {m} Gaussians): {p:.1f} dB")
    assert p >= 35, p
    assert (img != 255).any(axis=2).mean() > 0.2  # the donut fills a good part of the view
