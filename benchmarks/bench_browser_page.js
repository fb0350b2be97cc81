// Browser side of benchmarks/bench_browser.py (loaded into a headless Chromium page served
// from the repository root). Two functions:
//
//   benchOurs({recording, sizes, nFrames, camera})  the viewer's own path on a recording:
//       WebCodecs decode (the viewer's decoder worker) -> pipeline.setPlanes (upload + GPU
//       reassembly) -> pipeline.timeStages at each canvas size (preprocess, sort, draw)
//   benchPlayCanvas({module, ply, sizes, nFrames, camera})  PlayCanvas (npm `playcanvas`,
//       its own WebGPU device and unified gsplat renderer with GPU sorting) drawing the same
//       Gaussians (a `tele360 export-ply` frame) as a static splat from the same camera
//
// Timing: both sides record nFrames frames and wait for device.queue.onSubmittedWorkDone()
// once (rAF is capped at the display rate); time per frame = elapsed / nFrames.

import { createDecoder } from "../web/decode/decoder.js";
import { cameraFromJSON, resized, quatToMatrix } from "../web/camera.js";

/** Split a recording file's bytes into its records (raw ArrayBuffers, as a transport delivers). */
function splitRecords(buf) {
  const out = [];
  const dv = new DataView(buf);
  let off = 0;
  while (off + 16 <= buf.byteLength) {
    const len = dv.getUint32(off + 8, true);
    out.push(buf.slice(off, off + 16 + len));
    off += 16 + len;
  }
  return out;
}

const mean = (a) => (a.length ? a.reduce((x, y) => x + y, 0) / a.length : null);
const median = (a) => {
  if (!a.length) return null;
  const b = [...a].sort((x, y) => x - y);
  return b.length % 2 ? b[(b.length - 1) / 2] : (b[b.length / 2 - 1] + b[b.length / 2]) / 2;
};

/** Decode every frame of a recording one at a time (push, wait for its planes): per-frame
 * decode time (push -> complete planes back on the main thread). */
async function decodeAll(records, useWorker = true) {
  const frames = [];
  let header = null;
  let waiting = null;
  const dec = createDecoder({
    useWorker,
    onMessage: (m) => {
      if (m.type === "header") header = m.header;
      else if (m.type === "planes" && waiting) { const w = waiting; waiting = null; w(m); }
      else if (m.type === "fallback") { const w = waiting; waiting = null; if (w) w({ error: m.detail }); }
    },
  });
  for (const rec of records) {
    const kind = new Uint8Array(rec)[4];
    if (kind === 0x48) {
      dec.push(rec);
      continue;
    }
    const t0 = performance.now();
    const got = new Promise((resolve) => { waiting = resolve; });
    dec.push(rec);
    const m = await Promise.race([got, new Promise((r) => setTimeout(() => r({ error: "decode timeout (120 s)" }), 120000))]);
    if (m.error) throw new Error(m.error);
    frames.push({ ...m, decodeMs: performance.now() - t0 });
  }
  dec.close();
  return { header, frames };
}

function toB64(u8) {
  let bin = "";
  for (let i = 0; i < u8.length; i += 0x8000) bin += String.fromCharCode.apply(null, u8.subarray(i, i + 0x8000));
  return btoa(bin);
}

/** The viewer's path on a recording. frame: the frame index whose Gaussians are timed (the
 * exported PLY's); stages: timeStages names; accumFormat: override (attribution runs);
 * capture: also return our picture at the first size (RGBA base64); sortBackend: the
 * pipeline's ('auto' | 'gpu' | 'cpu', web/gpu/sort_backend.js); webBase: where the
 * GPU pipeline's web/ folder is (default this checkout's; bench_browser.py --baseline puts
 * an older commit's web/ + shaders/ under cache/ to time before and after in one run). */
export async function benchOurs({ recording, sizes = [[1024, 1024]], nFrames = 3, camera, frame = 1, framesToUse = null,
  stages = null, accumFormat = null, capture = false, sortBackend = "auto", webBase = "/web/" }) {
  const t0 = performance.now();
  const { createSplatPipeline } = await import(`${webBase}gpu/pipeline.js`);
  const { createDevice } = await import(`${webBase}gpu/device.js`);
  const buf = await (await fetch(recording)).arrayBuffer();
  let records = splitRecords(buf);
  if (framesToUse) records = records.slice(0, 1 + framesToUse);
  const { header, frames } = await decodeAll(records);
  const decodeMs = frames.map((f) => f.decodeMs);
  const { device, info } = await createDevice();
  const p = await createSplatPipeline({ device, views: header.views, tileWidth: header.tile_width, tileHeight: header.tile_height,
    fold: header.fold ?? true, accumFormat, sortBackend });
  const setMs = [];
  for (const f of frames) {
    await p.setPlanes(f.msb, f.lsb, f.meta);
    setMs.push(p.stats.setMs);
  }
  const target = frames.find((f) => f.meta.frameIndex === frame) || frames[frames.length - 1];
  await p.setPlanes(target.msb, target.lsb, target.meta); // time the exported frame's Gaussians
  // the first decode / setPlanes compile pipelines and grow buffers: report the median of
  // the later ones (the machine is shared: the median ignores a stall)
  const steady = (a) => (a.length > 1 ? a.slice(1) : a);
  const out = {
    profile: header.profile, views: header.views, tile: header.tile_width, codec: header.codec,
    frameIndex: target.meta.frameIndex, count: p.stats.count, frames: frames.length, adapter: info || null,
    accumFormat: p.drawer.accumFormat,
    decodeKeyMs: decodeMs[0], decodeMs: median(steady(decodeMs)), decodeAll: decodeMs,
    setPlanesMs: median(steady(setMs)), setPlanesAll: setMs, sizes: [],
  };
  for (const [w, h] of sizes) {
    const cam = resized(cameraFromJSON(camera), w, h);
    const px = await p.capturePixels(cam); // warm-up at this size (targets, pipelines)
    if (capture && !out.capture) out.capture = { width: w, height: h, rgba: toB64(new Uint8Array(px.rgba.buffer)) };
    const t = await p.timeStages(nFrames, cam, undefined, undefined, stages);
    out.sizes.push({ width: w, height: h, ...t });
  }
  p.destroy();
  device.destroy();
  out.wallS = (performance.now() - t0) / 1000;
  return out;
}

// ---- PlayCanvas -------------------------------------------------------------------------------
/** Our camera (OpenCV axes: x right, y down, z forward, camera-to-world wxyz) -> a PlayCanvas
 * camera entity pose (OpenGL axes: looks down -z, y up): R_gl = R_cv diag(1, -1, -1). */
export function glPose(cam) {
  const r = quatToMatrix(cam.rotation);
  const m = [r[0], -r[1], -r[2], r[3], -r[4], -r[5], r[6], -r[7], -r[8]];
  return { position: cam.center, matrix3: m };
}

export function quatFromMatrix(m) {
  const M = (a, b) => m[a * 3 + b];
  const t = M(0, 0) + M(1, 1) + M(2, 2);
  let q;
  if (t > 0) {
    const s = Math.sqrt(t + 1) * 2;
    q = [0.25 * s, (M(2, 1) - M(1, 2)) / s, (M(0, 2) - M(2, 0)) / s, (M(1, 0) - M(0, 1)) / s];
  } else if (M(0, 0) > M(1, 1) && M(0, 0) > M(2, 2)) {
    const s = Math.sqrt(1 + M(0, 0) - M(1, 1) - M(2, 2)) * 2;
    q = [(M(2, 1) - M(1, 2)) / s, 0.25 * s, (M(0, 1) + M(1, 0)) / s, (M(0, 2) + M(2, 0)) / s];
  } else if (M(1, 1) > M(2, 2)) {
    const s = Math.sqrt(1 + M(1, 1) - M(0, 0) - M(2, 2)) * 2;
    q = [(M(0, 2) - M(2, 0)) / s, (M(0, 1) + M(1, 0)) / s, 0.25 * s, (M(1, 2) + M(2, 1)) / s];
  } else {
    const s = Math.sqrt(1 + M(2, 2) - M(0, 0) - M(1, 1)) * 2;
    q = [(M(1, 0) - M(0, 1)) / s, (M(0, 2) + M(2, 0)) / s, (M(1, 2) + M(2, 1)) / s, 0.25 * s];
  }
  return q; // w, x, y, z
}

export async function benchPlayCanvas({ module, ply, sizes = [[1024, 1024]], nFrames = 3, camera, deviceType = "webgpu",
  jitterDeg = 0.05, capture = false }) {
  const t0 = performance.now();
  const pc = await import(module);
  const [w0, h0] = sizes[0];
  // Headless Chromium loses the WebGPU device as soon as a canvas context presents (DOM or
  // OffscreenCanvas; web/gpu/README.md). PlayCanvas supports hosts without a canvas
  // context ("externalBackbuffer": headless / custom surfaces): give it a canvas stand-in
  // whose getContext() returns null, and a texture to draw the frame into.
  const canvas = {
    width: w0, height: h0, clientWidth: w0, clientHeight: h0, style: {},
    getContext: () => null, addEventListener() {}, removeEventListener() {},
    getBoundingClientRect() { return { left: 0, top: 0, x: 0, y: 0, width: this.width, height: this.height }; },
  };
  const device = await pc.createGraphicsDevice(canvas, { deviceTypes: [deviceType], antialias: false, alpha: false });
  let backbuffer = null;
  const setBackbuffer = (w, h) => {
    if (!device.isWebGPU) return;
    backbuffer?.destroy();
    backbuffer = new pc.Texture(device, { name: "bench backbuffer", width: w, height: h, format: device.backBufferFormat,
      mipmaps: false, minFilter: pc.FILTER_NEAREST, magFilter: pc.FILTER_NEAREST });
    device.externalBackbuffer = backbuffer;
  };
  setBackbuffer(w0, h0);
  const opts = new pc.AppOptions();
  opts.graphicsDevice = device;
  opts.componentSystems = [pc.CameraComponentSystem, pc.GSplatComponentSystem];
  opts.resourceHandlers = [pc.GSplatHandler];
  const app = new pc.AppBase(canvas);
  app.init(opts);
  app.setCanvasFillMode(pc.FILLMODE_NONE);
  app.setCanvasResolution(pc.RESOLUTION_FIXED, w0, h0);
  const asset = new pc.Asset("frame", "gsplat", { url: ply });
  app.assets.add(asset);
  await new Promise((resolve, reject) => {
    asset.once("load", resolve);
    asset.once("error", (e) => reject(new Error(`PlayCanvas could not load ${ply}: ${e}`)));
    app.assets.load(asset);
  });
  const splat = new pc.Entity("splat");
  splat.addComponent("gsplat", { asset });
  app.root.addChild(splat);
  const camEnt = new pc.Entity("camera");
  const cj = cameraFromJSON(camera);
  camEnt.addComponent("camera", { clearColor: new pc.Color(0, 0, 0, 1), fov: (cj.fov[1] * 180) / Math.PI, nearClip: 0.01, farClip: 1000 });
  app.root.addChild(camEnt);
  const setPose = (cam) => {
    const { position, matrix3 } = glPose(cam);
    const [w, x, y, z] = quatFromMatrix(matrix3);
    camEnt.setPosition(position[0], position[1], position[2]);
    camEnt.setRotation(new pc.Quat(x, y, z, w));
  };
  app.start();
  app.autoRender = false; // frames only when we ask (app.renderNextFrame), never by rAF
  const wgpu = device.wgpu || null;
  const idle = () => (wgpu ? wgpu.queue.onSubmittedWorkDone() : new Promise((r) => { const gl = device.gl; gl.finish(); r(); }));
  const frame = () => {
    // one whole PlayCanvas frame: update (the gsplat manager schedules the sort), render, submit
    app.renderNextFrame = true;
    app.tick(performance.now());
  };
  const out = { deviceType: device.isWebGPU ? "webgpu" : device.isWebGL2 ? "webgl2" : "other", version: pc.version, sizes: [],
    renderer: app.scene?.gsplat?.currentRenderer ?? null, lost: false };
  device.on?.("devicelost", () => { out.lost = true; });
  for (const [w, h] of sizes) {
    Object.assign(canvas, { width: w, height: h, clientWidth: w, clientHeight: h });
    setBackbuffer(w, h);
    app.setCanvasResolution(pc.RESOLUTION_FIXED, w, h);
    app.resizeCanvas(w, h);
    const cam = resized(cj, w, h);
    // warm-up: shaders, the first sort, the work buffer
    for (let i = 0; i < 4; i++) {
      setPose(cam);
      frame();
      await idle();
    }
    // timed: the camera turns by jitterDeg each frame so every frame sorts again
    const tStart = performance.now();
    for (let i = 0; i < nFrames; i++) {
      const a = ((i % 2 ? 1 : -1) * jitterDeg * Math.PI) / 180;
      const c = Math.cos(a), s = Math.sin(a);
      // turn about the world y axis through the orbit target: approximate by rotating the centre
      const moved = { ...cam, center: [cam.center[0] * c + cam.center[2] * s, cam.center[1], -cam.center[0] * s + cam.center[2] * c] };
      setPose(moved);
      frame();
    }
    await idle();
    const frameMs = (performance.now() - tStart) / nFrames;
    const entry = { width: w, height: h, frame: frameMs };
    const st = app.stats && app.stats.frame;
    if (st) entry.pcStats = { gsplats: st.gsplats ?? null, gsplatSort: st.gsplatSort ?? null, gsplatBufferCopy: st.gsplatBufferCopy ?? null };
    out.sizes.push(entry);
  }
  if (capture) {
    // the picture at the first size, from the backbuffer texture
    const [w, h] = sizes[0];
    Object.assign(canvas, { width: w, height: h, clientWidth: w, clientHeight: h });
    setBackbuffer(w, h);
    app.setCanvasResolution(pc.RESOLUTION_FIXED, w, h);
    app.resizeCanvas(w, h);
    setPose(resized(cj, w, h));
    for (let i = 0; i < 3; i++) { frame(); await idle(); }
    const data = await backbuffer.read(0, 0, w, h, { immediate: true });
    const u8 = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
    let bin = "";
    for (let i = 0; i < u8.length; i += 0x8000) bin += String.fromCharCode.apply(null, u8.subarray(i, i + 0x8000));
    out.capture = { width: w, height: h, rgba: btoa(bin), bgra: /bgra/i.test(device.backBufferViewFormat || "") };
  }
  out.wallS = (performance.now() - t0) / 1000;
  app.destroy();
  return out;
}
