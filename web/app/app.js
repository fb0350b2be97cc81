// The viewer application: transport -> decoder (worker) -> GPU pipeline -> canvas, plus the
// on-screen messages and the window.tele360 API (documented in web/main.js).

import { WsTransport, wsUrl } from "../transport/ws.js";
import { WebRTCTransport } from "../transport/webrtc.js";
import { createDecoder } from "../decode/decoder.js";
import { ViewerUI, downloadDataUrl } from "./ui.js";
import { CameraControl } from "./camera_control.js";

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
  };
}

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
    if (config.camera) {
      try {
        this.cam.set(config.camera);
      } catch (e) {
        ui.notice("camera", `Ignoring the camera in the URL: ${errText(e)}`);
      }
    }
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
    this.ui.setMode(this.state.mode, this.state.modeReason);
    this.ui.setStatus("checking WebGPU…");
    const gpu = await this.initGpu();
    if (!gpu) return false;
    this.setupCanvas();
    this.cam.attach(this.canvas, () => this.requestRender());
    this.ui.snapshot.addEventListener("click", () => this.saveSnapshot());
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
    this.cam.attach(c, () => this.requestRender());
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
    const resize = () => {
      const canvas = this.canvas;
      const dpr = Math.min(window.devicePixelRatio || 1, 2);
      const max = (this.device && this.device.limits.maxTextureDimension2D) || 4096;
      const w = Math.max(16, Math.min(max, Math.round((canvas.clientWidth || 640) * dpr)));
      const h = Math.max(16, Math.min(max, Math.round((canvas.clientHeight || 480) * dpr)));
      if (canvas.width !== w || canvas.height !== h) {
        canvas.width = w;
        canvas.height = h;
        this.requestRender();
      }
    };
    resize();
    if (typeof ResizeObserver !== "undefined") {
      this.resizeObserver = new ResizeObserver(resize);
      this.resizeObserver.observe(this.canvas);
    }
    else window.addEventListener("resize", resize);
  }

  // ---- transport -----------------------------------------------------------------------
  makeTransport() {
    const onRecord = (buf) => this.decoder.push(buf);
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
    if (this.scheduled) return;
    this.scheduled = true;
    const run = () => {
      if (!this.scheduled) return;
      this.scheduled = false;
      this.enqueue(() => this.renderTick()).catch((e) => {
        console.error("tele360: render failed:", e);
        this.state.lastError = `render: ${errText(e)}`;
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
      this.current = m.meta;
      this.lastFrame = m;
      this.cam.learn(m.meta.cameras, m.meta.ranges);
      this.cam.updateStreamCameras(m.meta.cameras);
      if (m.type === "decoded") this.state.gaussians = m.count;
      shown = m.meta;
      this.dirty = true;
    }
    if (!this.dirty || !this.current) return;
    this.dirty = false;
    const cam = this.cameraJson();
    if (cam) await this.draw(p, cam);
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
      this.ui.snapshot.disabled = false;
      if (this.holdAt !== null && shown.frameIndex === this.holdAt) {
        this.state.held = true;
        this.holdAt = null;
      }
      this.resolveWaiters(shown);
    }
  }

  async draw(p, cam) {
    // present "2d" (read-back mode): the pipeline renders offscreen and puts the pixels
    // into the canvas's 2D context itself.
    p.render(cam);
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
  }

  // ---- API -------------------------------------------------------------------------------
  /** opts: nothing (the current view at the canvas size), a camera (JSON: at its own size;
   * "orbit:..." / "view:I": at the canvas size) or {camera?, width?, height?}. */
  async capture(opts) {
    let camera = null;
    let w = null;
    let h = null;
    if (opts && typeof opts === "object" && !("rotation" in opts) && ("camera" in opts || "width" in opts || "height" in opts)) {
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
      return this.pipeline.capture(cam, cam.width, cam.height);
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

  setCamera(spec) {
    this.cam.set(spec);
    this.requestRender();
    return this.getCamera();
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
      setCamera: (spec) => app.setCamera(spec),
      getCamera: () => app.getCamera(),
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
