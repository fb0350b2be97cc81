// The viewer application: transport -> decoder (worker) -> GPU pipeline -> canvas, plus the
// on-screen messages and the window.tele360 API (documented in web/main.js).

import { WsTransport, wsUrl } from "../transport/ws.js";
import { WebRTCTransport } from "../transport/webrtc.js";
import { createDecoder } from "../decode/decoder.js";
import { chooseRendition } from "../decode/renditions.js";
import { ViewerUI, downloadDataUrl } from "./ui.js";
import { CameraControl, unproject } from "./camera_control.js";
import { cameraFromJSON, cameraToJSON, makeCamera, quatToMatrix, resized } from "../camera.js";
import { FrameStats } from "./stats.js";
import { Quality } from "./quality.js";
import { UrlSync, cameraParam, parseCameraParam, withParam } from "./url_state.js";
import { PlaybackClient, fetchStreams } from "./playback.js";

const PIPELINE_MODULE = "../gpu/pipeline.js";
const DEVICE_MODULE = "../gpu/device.js";

export const MESSAGES = {
  webgpuMissing: {
    title: "WebGPU is not available in this browser",
    text: "The Tele360 viewer draws the performer with WebGPU. Open this page in a browser with WebGPU: " +
      "Chrome or Edge 113+ (Windows, macOS, ChromeOS, Android), Safari 26+, or Firefox 141+ on Windows. " +
      "On Linux, Chrome/Chromium needs the flags chrome://flags/#enable-unsafe-webgpu and #enable-vulkan " +
      "(or start it with --enable-unsafe-webgpu). The page must come from https:// or from localhost.",
  },
  noAdapter: {
    title: "WebGPU found no usable GPU",
    text: "navigator.gpu exists but no GPU adapter is available (the GPU or its driver may be blocklisted). " +
      "Update the graphics driver, or enable chrome://flags/#enable-unsafe-webgpu (Chrome/Chromium), then reload.",
  },
};

function params() {
  try {
    return new URLSearchParams(location.search);
  } catch (_) {
    return new URLSearchParams();
  }
}

function truthy(v) {
  return v !== null && v !== undefined && ["1", "true", "yes", "on"].includes(String(v).toLowerCase());
}

/** The page's settings: the template's #tele360-config JSON, data-stream on #tele360, the
 * /view/{stream} path, then URL parameters (stream, transport, decoded, worker, camera, bg). */
export function readConfig() {
  let cfg = {};
  const node = document.getElementById("tele360-config");
  if (node) {
    try {
      cfg = JSON.parse(node.textContent || "{}") || {};
    } catch (e) {
      console.warn("tele360: #tele360-config is not JSON:", e);
    }
  }
  if (typeof window.TELE360_CONFIG === "object" && window.TELE360_CONFIG) cfg = { ...cfg, ...window.TELE360_CONFIG };
  const p = params();
  const root = document.getElementById("tele360");
  let stream = p.get("stream") || cfg.stream || (root && root.dataset.stream) || "";
  if (!stream) {
    const m = /\/view\/([^/?#]+)/.exec(location.pathname);
    stream = m ? decodeURIComponent(m[1]) : "demo";
  }
  const enc = encodeURIComponent(stream);
  const sameStream = cfg.stream === stream;
  return {
    ...cfg,
    stream,
    ws: sameStream && cfg.ws ? cfg.ws : `/ws/${enc}`,
    ws_decoded: sameStream && cfg.ws_decoded ? cfg.ws_decoded : `/ws/${enc}?decoded=1`,
    // server/routers/webrtc.py: POST /offer with the stream id in the body; the page's
    // config says null when the server has no WebRTC
    webrtc_offer: p.get("offer") || cfg.webrtc_offer || "/offer",
    webrtc_available: !!p.get("offer") || cfg.webrtc_offer !== null,
    transport: (p.get("transport") || cfg.transport || "ws").toLowerCase() === "webrtc" ? "webrtc" : "ws",
    decoded: truthy(p.get("decoded")) || cfg.decoded === true,
    worker: p.get("worker") === null ? cfg.worker !== false : truthy(p.get("worker")),
    camera: p.get("camera") || cfg.camera || null,
    background: parseBackground(p.get("bg") || cfg.background),
    present: ["canvas", "readback"].includes(p.get("present")) ? p.get("present") : cfg.present || null,
    // docs/BROWSER.md "URL parameters"
    scale: num(p.get("scale")),
    dpr: num(p.get("dpr")),
    autoscale: p.get("autoscale") === null ? null : truthy(p.get("autoscale")),
    stereo: p.get("stereo") === null ? null : (p.get("stereo") === "cross" ? "cross" : truthy(p.get("stereo")) ? "parallel" : null),
    baseline: num(p.get("baseline")),
    info: truthy(p.get("info")),
    autoOrbit: truthy(p.get("autoorbit")),
    orbitSpeed: num(p.get("orbit_speed")) ?? 20,
    frameBudgetMs: num(p.get("budget_ms")),
  };
}

function num(v) {
  if (v === null || v === undefined || v === "") return null;
  const x = Number(v);
  return Number.isFinite(x) ? x : null;
}

export const DEFAULT_BASELINE = 0.064; // world units (metres for the performer): an adult's eye distance

function parseBackground(v) {
  if (Array.isArray(v) && v.length >= 3) return v.slice(0, 3).map(Number);
  if (typeof v === "string") {
    const m = /^#?([0-9a-f]{6})$/i.exec(v.trim());
    if (m) return [0, 2, 4].map((i) => parseInt(m[1].slice(i, i + 2), 16) / 255);
    const parts = v.split(",").map(Number);
    if (parts.length === 3 && parts.every((x) => Number.isFinite(x))) return parts.map((x) => (x > 1 ? x / 255 : x));
  }
  return [0, 0, 0];
}

function errText(e) {
  return e && e.message ? e.message : String(e);
}

export class ViewerApp {
  constructor(config, ui = new ViewerUI()) {
    this.config = config;
    this.ui = ui;
    this.canvas = ui.canvas;
    this.cam = new CameraControl();
    this.cameraTouched = false; // the URL gets ?camera= once the camera was moved or set
    if (config.camera) {
      try {
        this.cam.set(parseCameraParam(config.camera));
        this.cameraTouched = true;
      } catch (e) {
        ui.notice("camera", `Ignoring the camera in the URL: ${errText(e)}`);
      }
    }
    this.frameStats = new FrameStats();
    this.quality = new Quality({ scale: config.scale, dprCap: config.dpr, auto: config.autoscale });
    this.stereo = { mode: config.stereo || null, baseline: config.baseline ?? DEFAULT_BASELINE };
    this.autoOrbit = { on: false, speed: config.orbitSpeed, last: 0, raf: 0 };
    this.urlSync = new UrlSync(() => (this.cameraTouched ? cameraParam(this.cam, this.cameraJson()) : null));
    this.decoderStats = null;
    this.playback = null;
    this.streamList = [];
    this.state = {
      stream: config.stream,
      frameIndex: -1,
      framesShown: 0,
      framesReceived: 0,
      framesDropped: 0,
      gaussians: 0,
      mode: config.decoded ? "server-decoded" : "webcodecs",
      modeReason: config.decoded ? "requested with ?decoded=1" : "",
      transport: config.transport,
      connection: "idle",
      decodeIn: config.worker ? "worker" : "main thread",
      header: null,
      codec: null,
      probe: null,
      message: null,
      notices: [],
      gaps: 0,
      recordErrors: 0,
      lastError: null,
      reconnects: 0,
      held: false,
      fps: 0,
      ready: false,
      stats: null, // the overlay's numbers (window.tele360.stats)
      camera: null, // {kind, spec, view?, azimuth, elevation, distance, target, fovY}
      stereo: null,
      quality: null,
      autoOrbit: false,
      info: false,
      playback: null,
      streams: [],
    };
    this.pipeline = null;
    this.pipelineKey = "";
    this.pipelinePromise = null;
    this.latest = null; // newest complete frame not yet shown
    this.current = null; // meta of the frame on screen
    this.waiters = [];
    this.holdAt = null;
    this.dirty = false;
    this.scheduled = false;
    this.gpuChain = Promise.resolve();
    this.shownTimes = [];
    this.device = null;
    this.createPipeline = null;
    this.lastFrame = null;
    this.deviceRecoveries = 0;
    // "canvas": the pipeline draws into the WebGPU canvas. "readback": it renders offscreen
    // and puts the pixels into the canvas's 2D context (the pipeline's present: "2d";
    // headless Chromium loses the device on any WebGPU canvas present, so it starts in this
    // mode; ?present=canvas|readback overrides).
    this.present = config.present || (/HeadlessChrome/.test(navigator.userAgent) ? "readback" : "canvas");
    this.state.present = this.present;
  }

  // ---- start-up ------------------------------------------------------------------------
  async start() {
    await chooseRendition(this.config, this.state); // sets config.ws (or server-decoded mode)
    this.ui.setMode(this.state.mode, this.state.modeReason);
    this.ui.setStatus("checking WebGPU…");
    const gpu = await this.initGpu();
    if (!gpu) return false;
    this.setupCanvas();
    this.attachCamera(this.canvas);
    this.ui.snapshot.addEventListener("click", () => this.saveSnapshot());
    this.setupControls();
    this.decoder = createDecoder({ onMessage: (m) => this.onDecoderMessage(m), useWorker: this.config.worker });
    this.state.decodeIn = this.decoder.where;
    this.transport = this.makeTransport();
    this.transport.start();
    this.statusTimer = setInterval(() => this.refreshStatus(), 500);
    this.refreshStatus();
    this.state.ready = true;
    return true;
  }

  async initGpu() {
    if (!navigator.gpu) {
      this.fatal("webgpu-missing", MESSAGES.webgpuMissing.title, MESSAGES.webgpuMissing.text);
      return false;
    }
    let adapter = null;
    try {
      adapter = await navigator.gpu.requestAdapter();
    } catch (e) {
      console.warn("tele360: requestAdapter failed:", e);
    }
    if (!adapter) {
      this.fatal("webgpu-missing", MESSAGES.noAdapter.title, MESSAGES.noAdapter.text);
      return false;
    }
    this.adapter = adapter;
    try {
      await this.createGpuDevice();
    } catch (e) {
      this.fatal("webgpu-missing", MESSAGES.noAdapter.title, `${MESSAGES.noAdapter.text}\n(${errText(e)})`);
      return false;
    }
    try {
      const mod = await import(PIPELINE_MODULE);
      this.gpuModule = mod;
      this.createPipeline = mod.createSplatPipeline;
      if (typeof this.createPipeline !== "function") throw new Error(`${PIPELINE_MODULE} has no createSplatPipeline`);
    } catch (e) {
      this.fatal("error", "The viewer's GPU code failed to load", errText(e));
      return false;
    }
    return true;
  }

  /** The GPU pipeline's own device set-up (web/gpu/device.js: the limits and features it
   * needs); a plain device if that module is missing. */
  async createGpuDevice() {
    let made = null;
    try {
      const dev = await import(DEVICE_MODULE);
      made = await dev.createDevice({ onError: (msg) => { this.state.lastError = msg; } });
    } catch (e) {
      if (e instanceof TypeError && /import|fetch|module/i.test(e.message)) {
        const adapter = (await navigator.gpu.requestAdapter()) || this.adapter;
        made = { device: await adapter.requestDevice() };
      } else throw e;
    }
    const device = made.device;
    this.device = device;
    this.gpuInfo = made.info || null;
    device.lost.then((info) => this.onDeviceLost(device, info));
    return device;
  }

  /** A lost device (a GPU reset, or a browser whose WebGPU canvas presentation fails, as
   * headless Chromium's does) is replaced once, drawing through an offscreen read-back
   * into a 2D canvas from then on; a second loss is reported. */
  async onDeviceLost(device, info) {
    if (this.closed || device !== this.device || info.reason === "destroyed" && this.destroyingDevice) return;
    const why = `${info.message || info.reason || "unknown reason"}`;
    console.warn(`tele360: GPU device lost (${why})`);
    if (this.deviceRecoveries >= 1) {
      this.fatal("error", "The GPU device was lost", `${why}\nReload the page to start again.`);
      return;
    }
    this.deviceRecoveries = (this.deviceRecoveries || 0) + 1;
    const wasCanvas = this.present === "canvas";
    this.present = "readback";
    this.state.present = this.present;
    this.pipeline = null;
    this.pipelineKey = "";
    this.pipelinePromise = null;
    this.gpuChain = Promise.resolve();
    if (wasCanvas) this.replaceCanvas();
    // The GPU process may be restarting: try a few times before giving up.
    let lastErr = null;
    for (const waitMs of [0, 300, 1000, 2500]) {
      if (waitMs) await new Promise((r) => setTimeout(r, waitMs));
      try {
        await this.createGpuDevice();
        lastErr = null;
        break;
      } catch (e) {
        lastErr = e;
      }
    }
    if (lastErr) {
      this.fatal("error", "The GPU device was lost", `${why}; a new one could not be created: ${errText(lastErr)}`);
      return;
    }
    this.notice("gpu", null); // the old pipeline's "device lost" message
    this.notice("gpu-recovered", `The GPU device was lost (${why}). Restarted the GPU pipeline` +
      (wasCanvas ? ", drawing through an offscreen read-back (slower)." : "."));
    if (this.state.header) {
      if (!this.latest && this.lastFrame) this.latest = this.lastFrame;
      this.ensurePipeline(this.state.header);
    }
  }

  /** A fresh canvas element with the same id (a canvas keeps its first context type). */
  replaceCanvas() {
    const old = this.canvas;
    const c = old.cloneNode(false);
    c.width = old.width;
    c.height = old.height;
    old.replaceWith(c);
    this.canvas = c;
    this.ui.canvas = c;
    this.attachCamera(c);
    if (this.resizeObserver) {
      this.resizeObserver.disconnect();
      this.resizeObserver.observe(c);
    }
  }

  fatal(kind, title, text) {
    if (kind === "webgpu-missing") this.ui.setMode(null);
    this.state.message = { kind, title, text };
    this.ui.showMessage(kind, title, text);
    this.ui.setStatus(title);
    console.error(`tele360: ${title}: ${text}`);
  }

  setupCanvas() {
    this.resizeCanvas = () => {
      const canvas = this.canvas;
      const max = (this.device && this.device.limits.maxTextureDimension2D) || 4096;
      let [w, h] = this.quality.size(canvas.clientWidth || 640, canvas.clientHeight || 480, window.devicePixelRatio || 1, max);
      w = Math.max(16, w);
      h = Math.max(16, h);
      if (canvas.width !== w || canvas.height !== h) {
        canvas.width = w;
        canvas.height = h;
        this.requestRender();
        this.cameraChanged(false);
      }
      this.state.quality = { ...this.quality.describe(), width: w, height: h, cssWidth: canvas.clientWidth, cssHeight: canvas.clientHeight,
        devicePixelRatio: window.devicePixelRatio || 1 };
    };
    const resize = this.resizeCanvas;
    resize();
    if (typeof ResizeObserver !== "undefined") {
      this.resizeObserver = new ResizeObserver(resize);
      this.resizeObserver.observe(this.canvas);
    }
    window.addEventListener("resize", resize); // a devicePixelRatio change (zoom, another screen) too
  }

  // ---- camera and controls -------------------------------------------------------------
  attachCamera(canvas) {
    this.cam.onGesture = () => {
      this.cameraTouched = true;
      if (this.autoOrbit.on) this.setAutoOrbit(false);
    };
    this.cam.onDoubleClick = (x, y) => { this.recentreAt(x, y).catch((e) => console.warn("tele360: re-centre failed:", e)); };
    this.cam.attach(canvas, () => {
      this.requestRender();
      this.cameraChanged();
    });
  }

  /** The camera moved or was set: the view buttons, state.camera and, for a change made by
   * the user or the API (not a resize, not the first frame), the URL (throttled). A link
   * stays as it was opened until the camera moves. */
  cameraChanged(byUser = true) {
    this.state.camera = this.cam.info();
    this.ui.markView(this.cam.kind === "view" ? this.cam.viewIndex : -1);
    if (byUser && this.cameraTouched) this.urlSync.changed();
  }

  setCamera(spec) {
    this.cam.set(typeof spec === "string" ? parseCameraParam(spec) ?? "default" : spec);
    this.cameraTouched = spec !== "default" && spec !== null && spec !== undefined;
    if (!this.cameraTouched) this.urlSync.flush();
    this.requestRender();
    this.cameraChanged();
    return this.getCamera();
  }

  snapView(i) {
    const n = this.cam.viewCount || (this.state.header ? this.state.header.views : 0);
    if (!(i >= 0 && i < n)) return false;
    if (this.autoOrbit.on) this.setAutoOrbit(false);
    this.setCamera(`view:${i}`);
    return true;
  }

  resetView() {
    if (this.autoOrbit.on) this.setAutoOrbit(false);
    this.setCamera("default");
  }

  /** Canvas pixel (u, v) of a client (CSS) position, and which stereo eye it falls in. */
  canvasPoint(clientX, clientY) {
    const r = this.canvas.getBoundingClientRect();
    const u = ((clientX - r.left) * this.canvas.width) / Math.max(1, r.width);
    const v = ((clientY - r.top) * this.canvas.height) / Math.max(1, r.height);
    return { u, v };
  }

  /** Double-click / double-tap: re-centre the orbit on the Gaussian depth under the
   * pointer (pipeline.pickDepth: where the composited alpha reaches 0.5), or on the
   * performer centre when nothing solid is there. */
  async recentreAt(clientX, clientY) {
    await this.whenReady();
    const { u, v } = this.canvasPoint(clientX, clientY);
    let cam = this.cameraJson();
    let pu = u;
    if (this.stereo.mode) {
      const eyes = this.eyeViews(cam);
      const e = eyes.find((x) => u >= x.x && u < x.x + x.width) || eyes[0];
      cam = e.camera;
      pu = u - e.x;
    }
    const pick = await this.enqueue(() => this.pipeline.pickDepth(cam, pu, v));
    const point = pick ? unproject(cameraFromJSON(cam), pu, v, pick.depth) : this.cam.frameOrDefault().target.slice();
    this.cameraTouched = true;
    if (this.autoOrbit.on) this.setAutoOrbit(false);
    const c = this.cameraJson();
    this.cam.recentre(point, c.width, c.height);
    this.state.lastRecentre = { u, v, picked: !!pick, depth: pick ? pick.depth : null, point };
    this.requestRender();
    this.cameraChanged();
    return this.state.lastRecentre;
  }

  setAutoOrbit(on) {
    const a = this.autoOrbit;
    a.on = !!on;
    this.state.autoOrbit = a.on;
    this.ui.setPressed(this.ui.autoOrbit, a.on);
    cancelAnimationFrame(a.raf);
    clearTimeout(a.timer);
    if (!a.on) return;
    if (this.cam.kind !== "orbit") this.cam.toOrbit(this.canvas.width, this.canvas.height);
    this.cameraTouched = true;
    a.last = performance.now();
    const tick = () => {
      if (!a.on) return;
      const now = performance.now();
      const dt = Math.min(0.25, (now - a.last) / 1000);
      a.last = now;
      this.cam.orbitBy(a.speed * dt, 0);
      this.requestRender();
      this.cameraChanged();
      a.raf = requestAnimationFrame(tick);
      clearTimeout(a.timer);
      a.timer = setTimeout(tick, 100); // keeps turning where rAF is throttled
    };
    a.raf = requestAnimationFrame(tick);
    return a.on;
  }

  /** Side-by-side stereo: null (off), "parallel" (left eye on the left) or "cross". */
  setStereo(mode, baseline) {
    if (mode === true) mode = "parallel";
    this.stereo.mode = mode === "parallel" || mode === "cross" ? mode : null;
    if (Number.isFinite(baseline)) this.stereo.baseline = Math.max(0, baseline);
    this.state.stereo = this.stereo.mode ? { mode: this.stereo.mode, baseline: this.stereo.baseline } : null;
    this.ui.setPressed(this.ui.stereo, !!this.stereo.mode);
    this.ui.baseline.value = String(this.stereo.baseline);
    this.ui.baselineValue.textContent = `${this.stereo.baseline.toFixed(3)}`;
    if (this.stereo.mode) this.ui.stereoMode.value = this.stereo.mode;
    this.requestRender();
    return this.state.stereo;
  }

  /** The two eye cameras for a centre camera (JSON) at the canvas size: each half as wide,
   * fov_y kept, centres +-baseline/2 along the camera's x axis (parallel axes).
   * Returns [{camera, x, width, eye}] in screen order. */
  eyeViews(center, baseline = this.stereo.baseline, mode = this.stereo.mode || "parallel") {
    const c = cameraFromJSON(center);
    const W = c.width, H = c.height;
    const wl = Math.max(1, Math.floor(W / 2)), wr = Math.max(1, W - wl);
    const r = quatToMatrix(c.rotation);
    const xAxis = [r[0], r[3], r[6]];
    const eye = (sign, w) => {
      const half = resized(c, w, H);
      const ctr = c.center.map((v, i) => v + sign * (baseline / 2) * xAxis[i]);
      return cameraToJSON(makeCamera(half.rotation, ctr, half.fov, w, H));
    };
    const left = eye(-1, wl), right = eye(+1, wr);
    return mode === "cross"
      ? [{ camera: right, x: 0, width: wl, eye: "right" }, { camera: left, x: wl, width: wr, eye: "left" }]
      : [{ camera: left, x: 0, width: wl, eye: "left" }, { camera: right, x: wl, width: wr, eye: "right" }];
  }

  setQuality({ scale, dprCap, auto } = {}) {
    if (scale !== undefined && scale !== null) this.quality.setScale(scale);
    if (dprCap !== undefined && dprCap !== null) this.quality.setDprCap(dprCap);
    if (auto !== undefined && auto !== null) this.quality.setAuto(auto);
    this.syncQualityUI();
    if (this.resizeCanvas) this.resizeCanvas();
    return this.state.quality;
  }

  syncQualityUI() {
    const q = this.quality;
    this.ui.scale.value = String(q.scale);
    this.ui.scaleValue.textContent = `${Math.round(q.scale * 100)}%`;
    this.ui.scaleAuto.checked = q.auto;
    this.ui.scaleAutoValue.textContent = q.auto ? "on" : "off";
    const opts = [...this.ui.dpr.options].map((o) => o.value);
    if (!opts.includes(String(q.dprCap))) {
      const o = document.createElement("option");
      o.value = String(q.dprCap);
      o.textContent = `${q.dprCap}x`;
      this.ui.dpr.appendChild(o);
    }
    this.ui.dpr.value = String(q.dprCap);
    this.ui.dprValue.textContent = `device ${window.devicePixelRatio || 1}`;
  }

  setInfo(on) {
    this.state.info = !!on;
    this.ui.info.hidden = !on;
    this.ui.setPressed(this.ui.infoToggle, !!on);
    if (on) this.updateInfo();
    return this.state.info;
  }

  /** The page URL with the current camera (what 'Copy link' copies). */
  link() {
    const v = cameraParam(this.cam, this.cameraJson());
    return `${location.origin}${location.pathname}${withParam(location.search, "camera", v)}${location.hash}`;
  }

  async copyLink() {
    this.cameraTouched = true;
    this.urlSync.flush();
    const url = this.link();
    const field = this.ui.link;
    field.value = url;
    let copied = false;
    try {
      if (navigator.clipboard && window.isSecureContext) {
        await navigator.clipboard.writeText(url);
        copied = true;
      }
    } catch (_) { /* permission refused: select the text instead */ }
    if (!copied) {
      field.hidden = false;
      field.focus();
      field.select();
      try { copied = document.execCommand && document.execCommand("copy"); } catch (_) { copied = false; }
    }
    this.notice("link", copied ? "Link to this view copied." : "Copy this link (selected below).");
    clearTimeout(this.linkTimer);
    this.linkTimer = setTimeout(() => { field.hidden = true; this.notice("link", null); }, copied ? 3000 : 20000);
    return url;
  }

  setupControls() {
    const ui = this.ui;
    ui.reset.addEventListener("click", () => this.resetView());
    ui.autoOrbit.addEventListener("click", () => this.setAutoOrbit(!this.autoOrbit.on));
    ui.stereo.addEventListener("click", () => this.setStereo(this.stereo.mode ? null : ui.stereoMode.value || "parallel"));
    ui.infoToggle.addEventListener("click", () => this.setInfo(!this.state.info));
    ui.copyLink.addEventListener("click", () => { this.copyLink(); });
    ui.settingsToggle.addEventListener("click", () => {
      ui.settings.hidden = !ui.settings.hidden;
      ui.setPressed(ui.settingsToggle, !ui.settings.hidden);
    });
    ui.fullscreen.addEventListener("click", () => this.toggleFullscreen());
    ui.scale.addEventListener("input", () => this.setQuality({ scale: Number(ui.scale.value), auto: false }));
    ui.scaleAuto.addEventListener("change", () => this.setQuality({ auto: ui.scaleAuto.checked }));
    ui.dpr.addEventListener("change", () => this.setQuality({ dprCap: Number(ui.dpr.value) }));
    ui.baseline.addEventListener("input", () => this.setStereo(this.stereo.mode || ui.stereoMode.value, Number(ui.baseline.value)));
    ui.stereoMode.addEventListener("change", () => { if (this.stereo.mode) this.setStereo(ui.stereoMode.value); });
    ui.play.addEventListener("click", () => this.playbackAction("toggle"));
    ui.step.addEventListener("click", () => this.playbackAction("step"));
    ui.seek.addEventListener("input", () => { this.seekDragging = true; ui.playbackLabel.textContent = `seek to ${ui.seek.value}`; });
    ui.seek.addEventListener("change", () => {
      this.seekDragging = false;
      this.playbackAction("seek", Number(ui.seek.value));
    });
    window.addEventListener("keydown", (e) => this.onKey(e));
    this.syncQualityUI();
    this.setStereo(this.stereo.mode, this.stereo.baseline);
    this.setInfo(this.config.info);
    if (this.config.autoOrbit) this.setAutoOrbit(true);
    this.cameraChanged(false);
    this.setupPlayback();
    this.refreshStreams();
    this.streamsTimer = setInterval(() => this.refreshStreams(), 15000);
  }

  toggleFullscreen() {
    const root = this.ui.root;
    try {
      if (document.fullscreenElement) document.exitFullscreen();
      else if (root.requestFullscreen) root.requestFullscreen();
      else if (root.webkitRequestFullscreen) root.webkitRequestFullscreen();
    } catch (_) { /* refused */ }
  }

  onKey(e) {
    if (e.defaultPrevented || e.ctrlKey || e.metaKey || e.altKey) return;
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA" || t.isContentEditable)) return;
    const k = e.key;
    let handled = true;
    if (/^[1-9]$/.test(k)) handled = this.snapView(Number(k) - 1);
    else if (k === "0" || k === "r" || k === "R") this.resetView();
    else if (k === "o" || k === "O") this.setAutoOrbit(!this.autoOrbit.on);
    else if (k === "i" || k === "I") this.setInfo(!this.state.info);
    else if (k === "v" || k === "V") this.setStereo(this.stereo.mode ? null : this.ui.stereoMode.value || "parallel");
    else if (k === "l" || k === "L") this.copyLink();
    else if (k === "f" || k === "F") this.toggleFullscreen();
    else if (k === " " && this.playback) this.playbackAction("toggle");
    else if (k === "." && this.playback) this.playbackAction("step");
    else if (k === "," && this.playback && this.state.frameIndex > 0) this.playbackAction("seek", this.state.frameIndex - 1);
    else if (k.startsWith("Arrow") || k === "+" || k === "=" || k === "-" || k === "_") {
      if (this.cam.kind !== "orbit") this.cam.toOrbit(this.canvas.width, this.canvas.height);
      else this.cam.orbit = this.cam.resolvedOrbit();
      this.cameraTouched = true;
      if (this.autoOrbit.on) this.setAutoOrbit(false);
      const step = e.shiftKey ? 20 : 5;
      if (k === "ArrowLeft") this.cam.orbitBy(step, 0);
      else if (k === "ArrowRight") this.cam.orbitBy(-step, 0);
      else if (k === "ArrowUp") this.cam.orbitBy(0, step);
      else if (k === "ArrowDown") this.cam.orbitBy(0, -step);
      else if (k === "+" || k === "=") this.cam.zoomBy(0.9);
      else this.cam.zoomBy(1 / 0.9);
      this.requestRender();
      this.cameraChanged();
    } else handled = false;
    if (handled) e.preventDefault();
  }

  // ---- playback and streams ------------------------------------------------------------
  setupPlayback() {
    const c = this.config;
    if (!c.control || c.controls === false) return;
    this.playback = new PlaybackClient(c.control, {
      initial: c.playback || null,
      onState: (st) => {
        this.state.playback = st;
        this.ui.setPlayback(st, this.state.frameIndex, this.seekDragging);
      },
      onError: (msg) => this.notice("playback", msg),
    });
    if (c.playback) {
      this.state.playback = c.playback;
      this.ui.setPlayback(c.playback, -1, false);
    }
    this.playback.start();
  }

  /** "play" | "pause" | "toggle" | "step" | "seek" (frame): the server's playback control. */
  async playbackAction(action, frame) {
    if (!this.playback) throw new Error("this stream has no playback controls (it is live)");
    this.notice("playback", null);
    if (action === "toggle") return this.playback.toggle();
    return this.playback.send(action, frame);
  }

  async refreshStreams() {
    const url = this.config.streams || "/api/streams";
    const list = await fetchStreams(url);
    this.streamList = list;
    this.state.streams = list.map((s) => s.id);
    this.ui.setStreams(list, this.config.stream, (id) => this.switchStream(id));
  }

  /** Open another stream (the stream picker): its viewer page, keeping the URL's settings
   * but not the camera (another scene). */
  switchStream(id) {
    if (id === this.config.stream) return;
    const search = withParam(withParam(location.search, "camera", null), "stream", null);
    location.assign(`/view/${encodeURIComponent(id)}${search}`);
  }

  // ---- transport -----------------------------------------------------------------------
  makeTransport() {
    const onRecord = (buf) => {
      this.frameStats.onRecord(buf); // before the buffer moves to the worker
      this.decoder.push(buf);
    };
    const onState = (s, info) => this.onTransportState(s, info);
    if (this.config.transport === "webrtc" && !this.config.webrtc_available) {
      this.notice("transport", "This server offers no WebRTC (its signaling endpoint is off): using the WebSocket instead.");
      this.config.transport = "ws";
      this.state.transport = "ws";
    }
    if (this.config.transport === "webrtc") {
      return new WebRTCTransport({ offerUrl: this.config.webrtc_offer, stream: this.config.stream,
        decoded: this.state.mode === "server-decoded", onRecord, onState });
    }
    return new WsTransport({ url: wsUrl(this.state.mode === "server-decoded" ? this.config.ws_decoded : this.config.ws), onRecord, onState });
  }

  onTransportState(s, info) {
    this.state.connection = s;
    queueMicrotask(() => this.refreshStatus());
    const id = this.config.stream;
    if (s === "retrying") {
      this.state.reconnects++;
      this.decoder.gap(`transport ${info.why}`);
      const secs = (info.delayMs / 1000).toFixed(1);
      if (info.why === "stream-missing") {
        this.setMessage("stream-missing", `Stream "${id}" is not live`,
          `The server has no stream named "${id}"${info.reason ? ` (${info.reason})` : ""}. ` +
          `Checking again every few seconds: the viewer starts by itself when the stream goes live.\n` +
          `Next check in ${secs} s. All streams: ${location.origin}/`);
      } else if (info.why === "busy") {
        this.setMessage("server-gone", "The stream is full", `${info.reason || "Too many viewers."} Retrying in ${secs} s…`);
      } else if (info.why === "source-failed") {
        this.setMessage("stream-missing", `Stream "${id}" failed to start`, `${info.reason}\nRetrying in ${secs} s…`);
      } else {
        this.setMessage("server-gone", "Connection to the server lost",
          `Retrying in ${secs} s (attempt ${info.attempt})…${info.reason ? ` [${info.code}: ${info.reason}]` : info.code ? ` [close code ${info.code}]` : ""}\n` +
          "The viewer resumes by itself when the server is back; the last picture stays on screen.");
      }
    } else if (s === "failed") {
      if (info.why === "no-server-decoder") {
        this.setMessage("failed", "This stream cannot be shown in this browser",
          `Your browser cannot decode ${this.codecName()} and this server has no server-side decoder (${info.reason}). ` +
          "Use a browser with a decoder for this codec, or ask for a VP9/AV1 stream.");
      } else {
        this.setMessage("failed", "The server refused the connection", `${info.reason || info.why} (code ${info.code})`);
      }
    }
  }

  setMessage(kind, title, text) {
    this.state.message = kind ? { kind, title, text } : null;
    this.ui.showMessage(kind, title, text);
  }

  codecName() {
    const h = this.state.header;
    return h ? `${h.codec.toUpperCase()} (${(h.codec_strings && h.codec_strings.msb) || "?"})` : "this codec";
  }

  switchToServerDecoded(reason, detail) {
    if (this.state.mode === "server-decoded") {
      this.setMessage("error", "Decoding failed", `${detail}`);
      return;
    }
    this.state.mode = "server-decoded";
    this.state.modeReason = detail;
    const h = this.state.header;
    const what = reason === "codec-missing"
      ? `${detail}.`
      : `The browser's video decoder failed (${detail}).`;
    const text = `${what} Switched to server-decoded mode: the server decodes ${h ? h.codec.toUpperCase() : "the video"} ` +
      "and sends the decoded Gaussians (more bandwidth, same picture).";
    this.notice("codec-missing", text);
    this.ui.setMode("server-decoded", detail);
    console.warn("tele360:", text);
    this.decoder.gap("switching to server-decoded mode");
    if (this.transport.kind === "webrtc") this.transport.setDecoded(true);
    else this.transport.setUrl(wsUrl(this.config.ws_decoded));
  }

  notice(kind, text) {
    this.state.notices = this.state.notices.filter((n) => n.kind !== kind);
    if (text) this.state.notices.push({ kind, text });
    this.ui.notice(kind, text);
  }

  // ---- decoder messages ------------------------------------------------------------------
  onDecoderMessage(m) {
    switch (m.type) {
      case "header": {
        this.state.header = m.header;
        this.state.codec = m.header.codec;
        this.cam.headerTarget = m.header.extra && Array.isArray(m.header.extra.target) ? m.header.extra.target.map(Number) : null;
        this.ui.setViews(m.header.views, (i) => this.snapView(i));
        if (this.state.connection !== "closed") this.state.connection = "open";
        const k = this.state.message && this.state.message.kind;
        if (k === "server-gone" || k === "stream-missing") this.setMessage(null);
        this.ensurePipeline(m.header);
        break;
      }
      case "probe":
        this.state.probe = m;
        break;
      case "planes":
      case "decoded":
        this.frameStats.onDecoded(m.meta);
        if (m.stats) this.decoderStats = m.stats;
        this.state.framesReceived++;
        if (this.latest) this.state.framesDropped++; // replaced before it was shown: dropped whole
        this.latest = m;
        this.requestRender();
        break;
      case "gap":
        this.state.gaps++;
        break;
      case "fallback":
        this.switchToServerDecoded(m.reason, m.detail);
        break;
      case "record-error":
        this.state.recordErrors++;
        this.state.lastError = `${m.name || "RecordError"}: ${m.message}`;
        console.warn("tele360: record refused:", this.state.lastError);
        break;
      default:
        break;
    }
  }

  ensurePipeline(h) {
    const key = JSON.stringify([h.views, h.tile_width, h.tile_height, h.fold]);
    if (key === this.pipelineKey && this.pipelinePromise) return this.pipelinePromise;
    this.pipelineKey = key;
    const old = this.pipeline;
    this.pipeline = null;
    this.cam.reset();
    this.pipelinePromise = this.enqueue(async () => {
      if (old && typeof old.destroy === "function") {
        try { old.destroy(); } catch (_) { /* already gone */ }
      }
      const p = await this.createPipeline({
        device: this.device, canvas: this.canvas, present: this.present === "canvas" ? "webgpu" : "2d", views: h.views, tileWidth: h.tile_width,
        tileHeight: h.tile_height, fold: h.fold, background: this.config.background,
        shaderBase: this.config.shaders ? new URL(this.config.shaders, location.href).href : undefined,
        onMessage: (text) => this.notice("gpu", text),
      });
      if (this.pipelineKey === key) this.pipeline = p;
      return p;
    }).catch((e) => {
      this.fatal("error", "The GPU pipeline could not be created", errText(e));
      throw e;
    });
    this.pipelinePromise.then(() => this.requestRender(), () => {});
    return this.pipelinePromise;
  }

  // ---- rendering -------------------------------------------------------------------------
  /** Run GPU work in order (frame uploads, renders, captures, read-backs never interleave). */
  enqueue(fn) {
    const p = this.gpuChain.then(fn);
    this.gpuChain = p.catch(() => {});
    return p;
  }

  requestRender() {
    this.dirty = true;
    if (this.scheduled || this.rendering) return; // the tick in flight looks at `dirty` when it ends
    this.scheduled = true;
    const run = () => {
      if (!this.scheduled) return;
      this.scheduled = false;
      this.rendering = true;
      this.enqueue(() => this.renderTick()).catch((e) => {
        console.error("tele360: render failed:", e);
        this.state.lastError = `render: ${errText(e)}`;
      }).finally(() => {
        this.rendering = false;
        if ((this.dirty || this.latest) && this.pipeline && !this.closed) this.requestRender();
      });
    };
    requestAnimationFrame(run);
    setTimeout(run, 100); // a hidden or throttled page still shows frames, just later
  }

  cameraJson() {
    return this.cam.camera(this.canvas.width, this.canvas.height);
  }

  async renderTick() {
    const p = this.pipeline;
    if (!p) return;
    let shown = null;
    if (this.latest && !this.state.held) {
      const m = this.latest;
      this.latest = null;
      if (m.type === "planes") await p.setPlanes(m.msb, m.lsb, m.meta);
      else await p.setDecoded({ count: m.count, maskBits: m.maskBits, planes: m.planes }, m.meta);
      this.frameStats.onReassembled(p.stats.setMs);
      this.current = m.meta;
      this.lastFrame = m;
      const fresh = !this.cam.frame;
      this.cam.learn(m.meta.cameras, m.meta.ranges);
      this.cam.updateStreamCameras(m.meta.cameras);
      if (fresh) this.cameraChanged(false);
      if (m.type === "decoded") this.state.gaussians = m.count;
      shown = m.meta;
      this.dirty = true;
    }
    if (!this.dirty || !this.current) return;
    this.dirty = false;
    const cam = this.cameraJson();
    if (cam) await this.draw(p, cam, shown);
    if (shown) {
      const st = p.stats || {};
      const g = st.gaussians ?? st.count ?? st.numGaussians;
      if (Number.isFinite(g)) this.state.gaussians = g;
      this.state.frameIndex = shown.frameIndex;
      this.state.framesShown++;
      const now = performance.now();
      this.shownTimes.push(now);
      while (this.shownTimes.length > 1 && now - this.shownTimes[0] > 2000) this.shownTimes.shift();
      this.ui.setFrame(shown.frameIndex, this.state.framesShown);
      if (this.state.playback) this.ui.setPlayback(this.state.playback, shown.frameIndex, this.seekDragging);
      this.ui.snapshot.disabled = false;
      if (this.holdAt !== null && shown.frameIndex === this.holdAt) {
        this.state.held = true;
        this.holdAt = null;
      }
      this.resolveWaiters(shown);
    }
  }

  /** Draw the current frame (mono, or the two stereo eyes), timing its GPU work for the
   * overlay (stats.js) and the automatic render scale (quality.js). */
  async draw(p, cam, shown) {
    const q = this.device.queue;
    // the previous read-back present must finish first (its canvas write), and timing
    // needs the queue idle
    if (p.lastPresented) await p.lastPresented;
    await q.onSubmittedWorkDone();
    const views = this.stereo.mode ? this.eyeViews(cam) : null;
    const budget = this.config.frameBudgetMs || 1000 / Math.max(1, (this.state.header && this.state.header.fps) || 30);
    const meta = shown;
    const onTimes = (t) => {
      this.frameStats.onDrawn(t, meta);
      if (this.quality.observe(t.sort + t.draw, budget) && this.resizeCanvas) this.resizeCanvas();
    };
    // present "2d" (read-back mode): the pipeline renders offscreen and puts the pixels
    // into the canvas's 2D context itself.
    p.render(cam, { views, onTimes });
  }

  resolveWaiters(meta) {
    const info = { frameIndex: meta.frameIndex, framesShown: this.state.framesShown, keyframe: meta.keyframe, gaussians: this.state.gaussians };
    this.waiters = this.waiters.filter((w) => {
      if (w.index === null || w.index === undefined ? this.state.framesShown >= w.shownTarget : meta.frameIndex === w.index) {
        clearTimeout(w.timer);
        w.resolve(info);
        return false;
      }
      return true;
    });
  }

  refreshStatus() {
    const s = this.state;
    const h = s.header;
    const n = this.shownTimes.length;
    s.fps = n > 1 ? (1000 * (n - 1)) / Math.max(1, this.shownTimes[n - 1] - this.shownTimes[0]) : 0;
    if (n && performance.now() - this.shownTimes[n - 1] > 2000) s.fps = 0;
    const parts = [];
    parts.push(`${s.transport === "webrtc" ? "WebRTC" : "WebSocket"} ${s.connection}`);
    parts.push(`"${s.stream}"`);
    if (h) parts.push(`${h.codec.toUpperCase()} ${h.views}×${h.tile_width}×${h.tile_height}`);
    parts.push(s.mode === "server-decoded" ? "server-decoded" : `WebCodecs (${s.decodeIn})`);
    if (s.gaussians) parts.push(`${s.gaussians.toLocaleString("en-US")} Gaussians`);
    parts.push(`${s.fps.toFixed(1)} fps`);
    if (s.held) parts.push("held");
    this.ui.setStatus(parts.join(" · "));
    s.stats = this.computeStats();
    if (s.info) this.updateInfo(s.stats);
  }

  /** The overlay's numbers (docs/BROWSER.md "Overlay"; stages in stats.js). */
  computeStats() {
    const s = this.state;
    const f = this.frameStats.snapshot();
    const d = this.decoderStats || {};
    const pst = (this.pipeline && this.pipeline.stats) || {};
    const n = this.shownTimes.length;
    const fps = n > 1 ? (1000 * (n - 1)) / Math.max(1, this.shownTimes[n - 1] - this.shownTimes[0]) : 0;
    const dropped = {
      replaced: s.framesDropped, // decoded but replaced by a newer one before it was drawn
      decoderBehind: d.droppedBehind || 0, // dropped by the decoder to catch up (to the next keyframe)
      incomplete: d.incompleteDropped || 0, // one half of the frame never came out
      present: pst.dropped || 0, // read-back present still busy
    };
    dropped.total = dropped.replaced + dropped.decoderBehind + dropped.incomplete;
    return {
      fps: Math.round((n && performance.now() - this.shownTimes[n - 1] > 2000 ? 0 : fps) * 10) / 10,
      frameIndex: s.frameIndex,
      framesShown: s.framesShown,
      framesReceived: s.framesReceived,
      gaussians: s.gaussians,
      drawn: pst.drawn ?? 0,
      stages: f.stages,
      latencyMs: f.latencyMs,
      gpuFrameMs: f.gpuFrameMs,
      bitrateBps: f.bitrateBps,
      bytesReceived: f.bytesReceived,
      transport: s.transport,
      connection: s.connection,
      mode: s.mode,
      decodeIn: s.decodeIn,
      codec: s.codec,
      dropped,
      render: { width: this.canvas.width, height: this.canvas.height, scale: this.quality.scale, dprCap: this.quality.dprCap,
        auto: this.quality.auto, stereo: this.stereo.mode, present: this.present },
      camera: this.cam.describe(),
      playback: s.playback ? s.playback.state : null,
      last: f.last,
    };
  }

  updateInfo(st = this.computeStats()) {
    const ms = (v) => (v === null || v === undefined ? "–" : `${v < 10 ? v.toFixed(1) : Math.round(v)} ms`);
    const g = st.stages;
    const rate = st.bitrateBps >= 1e6 ? `${(st.bitrateBps / 1e6).toFixed(1)} Mbit/s` : `${Math.round(st.bitrateBps / 1e3)} kbit/s`;
    const mode = st.mode === "server-decoded" ? "server-decoded" : `WebCodecs (${st.decodeIn})`;
    this.ui.setInfo([
      ["fps", "fps", st.fps.toFixed(1)],
      ["frame", "frame", `${st.frameIndex < 0 ? "–" : st.frameIndex}${st.playback ? ` (${st.playback})` : ""} · shown ${st.framesShown}`],
      ["stages", "receive / decode / reassemble", `${ms(g.receive)} / ${ms(g.decode)} / ${ms(g.reassemble)}`],
      ["gpu", "sort / draw", `${ms(g.sort)} / ${ms(g.draw)}${g.present ? ` (+ present ${ms(g.present)})` : ""}`],
      ["latency", "latency", ms(st.latencyMs)],
      ["gaussians", "Gaussians", `${st.gaussians.toLocaleString("en-US")} (drawn ${st.drawn.toLocaleString("en-US")})`],
      ["bitrate", "received", rate],
      ["transport", "transport / decoder", `${st.transport === "webrtc" ? "WebRTC" : "WebSocket"} (${st.connection}) / ${mode}`],
      ["dropped", "dropped", `${st.dropped.total}${st.dropped.present ? ` (+${st.dropped.present} not presented)` : ""}`],
      ["render", "render", `${st.render.width}×${st.render.height} · scale ${Math.round(st.render.scale * 100)}%${st.render.auto ? " auto" : ""} · dpr ≤ ${st.render.dprCap}${st.render.stereo ? ` · stereo ${st.render.stereo}` : ""}`],
      ["camera", "camera", st.camera],
    ]);
  }

  // ---- API -------------------------------------------------------------------------------
  /** opts: nothing (the current view at the canvas size), a camera (JSON: at its own size;
   * "orbit:..." / "view:I": at the canvas size) or {camera?, width?, height?}. */
  async capture(opts) {
    let camera = null;
    let w = null;
    let h = null;
    if (opts && typeof opts === "object" && !("rotation" in opts) && ("camera" in opts || "width" in opts || "height" in opts || "stereo" in opts)) {
      if (opts.width) w = Math.trunc(opts.width);
      if (opts.height) h = Math.trunc(opts.height);
      if (opts.camera) camera = opts.camera;
    } else if (opts) {
      camera = opts;
    }
    await this.whenReady();
    return this.enqueue(async () => {
      let cam;
      if (camera) {
        const c = new CameraControl();
        c.frame = this.cam.frame;
        c.cameras = this.cam.cameras;
        c.set(camera);
        if (c.kind === "json") {
          w = w || c.json.width;
          h = h || c.json.height;
        }
        cam = c.camera(w || this.canvas.width, h || this.canvas.height);
      } else {
        cam = this.cam.camera(w || this.canvas.width, h || this.canvas.height);
      }
      const stereo = opts && typeof opts === "object" && "stereo" in opts ? opts.stereo : this.stereo.mode;
      if (!stereo) return this.pipeline.capture(cam, cam.width, cam.height);
      // stereo: the two eyes side by side, as on screen
      const eyes = this.eyeViews(cam, this.stereo.baseline, stereo === true ? "parallel" : stereo);
      const rgba = new Uint8ClampedArray(cam.width * cam.height * 4);
      for (const e of eyes) {
        const px = await this.pipeline.capturePixels(e.camera, e.width, cam.height);
        for (let y = 0; y < cam.height; y++) rgba.set(px.rgba.subarray(y * e.width * 4, (y + 1) * e.width * 4), (y * cam.width + e.x) * 4);
      }
      return this.gpuModule.encodePNG(rgba, cam.width, cam.height);
    });
  }

  async whenReady() {
    if (this.pipelinePromise) await this.pipelinePromise;
    if (!this.pipeline) throw new Error("no stream header yet: nothing to show");
    if (!this.current) await this.waitForFrame(null);
  }

  async readbackCodes() {
    await this.whenReady();
    return this.enqueue(() => this.pipeline.readbackCodes());
  }

  waitForFrame(index = null, { timeoutMs = 60000, hold = false } = {}) {
    if (hold) {
      if (index === null || index === undefined) return Promise.reject(new Error("waitForFrame(null, {hold: true}): give a frame index"));
      this.state.held = false;
      this.holdAt = index;
    }
    if (index !== null && index !== undefined && this.current && this.current.frameIndex === index && (!hold || this.state.held)) {
      return Promise.resolve({ frameIndex: index, framesShown: this.state.framesShown, gaussians: this.state.gaussians });
    }
    return new Promise((resolve, reject) => {
      const w = { index, shownTarget: this.state.framesShown + 1, resolve, reject };
      w.timer = setTimeout(() => {
        this.waiters = this.waiters.filter((x) => x !== w);
        reject(new Error(`waitForFrame(${index}): not shown within ${timeoutMs} ms (last shown ${this.state.frameIndex})`));
      }, timeoutMs);
      this.waiters.push(w);
    });
  }

  hold() {
    this.state.held = true;
  }

  release() {
    this.state.held = false;
    this.holdAt = null;
    this.requestRender();
  }

  getCamera() {
    return this.cameraJson();
  }

  async saveSnapshot() {
    try {
      const url = await this.capture();
      downloadDataUrl(url, `tele360-${this.config.stream}-frame${this.state.frameIndex}.png`);
    } catch (e) {
      this.notice("snapshot", `Snapshot failed: ${errText(e)}`);
    }
  }

  close() {
    this.closed = true;
    clearInterval(this.statusTimer);
    clearInterval(this.streamsTimer);
    if (this.playback) this.playback.stop();
    this.setAutoOrbit(false);
    if (this.transport) this.transport.close();
    if (this.decoder) this.decoder.close();
  }

  /** The object exposed as window.tele360. */
  api() {
    const app = this;
    return {
      version: 1,
      get state() { return app.state; },
      get config() { return app.config; },
      capture: (opts) => app.capture(opts),
      get stats() { return app.computeStats(); },
      setCamera: (spec) => app.setCamera(spec),
      getCamera: () => app.getCamera(),
      cameraInfo: () => app.cam.info(),
      snapView: (i) => app.snapView(i),
      resetView: () => app.resetView(),
      setAutoOrbit: (on) => app.setAutoOrbit(on),
      setStereo: (mode, baseline) => app.setStereo(mode, baseline),
      eyeViews: (camera) => app.eyeViews(camera || app.getCamera()),
      setQuality: (q) => app.setQuality(q),
      setInfo: (on) => app.setInfo(on),
      link: () => app.link(),
      copyLink: () => app.copyLink(),
      recentreAt: (x, y) => app.recentreAt(x, y),
      playback: (action, frame) => app.playbackAction(action, frame),
      refreshStreams: () => app.refreshStreams(),
      readbackCodes: () => app.readbackCodes(),
      waitForFrame: (index, opts) => app.waitForFrame(index, opts),
      hold: () => app.hold(),
      release: () => app.release(),
      saveSnapshot: () => app.saveSnapshot(),
      timeStages: (n) => app.enqueue(() => app.pipeline.timeStages(n)),
      transportStats: () => (app.transport ? { ...app.transport.stats } : null),
      get pipeline() { return app.pipeline; },
      get app() { return app; },
    };
  }
}
