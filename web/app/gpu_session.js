// The GPU side of the viewer: the WebGPU device (web/gpu/device.js), one splat pipeline per
// stream layout (web/gpu/pipeline.js), the queue of GPU work, and recovery from a lost device.
//
// Present modes: "canvas", the pipeline draws into the WebGPU canvas; "readback", it renders
// offscreen and puts the pixels into the canvas's 2D context (the pipeline's present "2d").
// Headless Chromium loses the device on any WebGPU canvas present, so it starts in readback;
// ?present=canvas|readback overrides.
//
// The web/gpu modules are imported statically: they must load without WebGPU (only calls
// touch GPU globals), so a browser without it gets the webgpu-missing message
// (tests/test_browser_e2e.py test_webgpu_missing_message).

import { createDevice, sharedDevice } from "../gpu/device.js";
import { createSplatPipeline } from "../gpu/pipeline.js";
import { MESSAGES, errText } from "./messages.js";

/** The waits between attempts at a new device after a loss (the GPU process may be restarting). */
const RECOVERY_WAITS_MS = [0, 300, 1000, 2500];

export class GpuSession {
  /** canvas(): the canvas element now; replaceCanvas(): put a fresh one in its place (a
   * canvas keeps its first context type); onLayout(): a new stream layout (the camera
   * forgets the performer); onReady(): a pipeline is ready to draw; onRecovered(): a new
   * device replaced a lost one (draw the last frame again). */
  constructor({ config, state, messages, canvas, replaceCanvas, onLayout, onReady, onRecovered }) {
    this.config = config;
    this.state = state;
    this.messages = messages;
    this.canvas = canvas;
    this.replaceCanvas = replaceCanvas;
    this.onLayout = onLayout;
    this.onReady = onReady;
    this.onRecovered = onRecovered;
    this.device = null;
    this.gpuInfo = null;
    this.pipeline = null;
    this.pipelineKey = "";
    this.ladderKey = null; // the ladder (and views) of the pipeline's stream: its rungs keep the camera
    this.pipelinePromise = null;
    this.chain = Promise.resolve();
    this.recoveries = 0;
    this.closed = false;
    this.present = config.present || (/HeadlessChrome/.test(navigator.userAgent) ? "readback" : "canvas");
    state.present = this.present;
  }

  /** A device, or the message saying why not (false). */
  async open() {
    if (!navigator.gpu) {
      this.messages.fatal("webgpu-missing", MESSAGES.webgpuMissing.title, MESSAGES.webgpuMissing.text);
      return false;
    }
    try {
      await this.createDevice();
    } catch (e) {
      this.messages.fatal("webgpu-missing", MESSAGES.noAdapter.title, `${MESSAGES.noAdapter.text}\n(${errText(e)})`);
      return false;
    }
    return true;
  }

  async createDevice() {
    // embedded players (web/player.js) share the page's one device
    const make = this.config.embedded ? sharedDevice : createDevice;
    const made = await make({ onError: (msg) => { this.state.lastError = msg; } });
    const device = made.device;
    this.device = device;
    this.gpuInfo = made.info || null;
    device.lost.then((info) => this.onDeviceLost(device, info));
    return device;
  }

  /** A lost device (a GPU reset, or a browser whose WebGPU canvas present fails, as headless
   * Chromium's does) is replaced once, drawing through the read-back present from then on;
   * a second loss is reported. */
  async onDeviceLost(device, info) {
    if (this.closed || device !== this.device) return;
    const why = `${info.message || info.reason || "unknown reason"}`;
    console.warn(`tele360: GPU device lost (${why})`);
    if (this.recoveries >= 1) {
      this.messages.fatal("error", "The GPU device was lost", `${why}\nReload the page to start again.`);
      return;
    }
    this.recoveries++;
    const wasCanvas = this.present === "canvas";
    this.present = "readback";
    this.state.present = this.present;
    this.pipeline = null;
    this.pipelineKey = "";
    this.pipelinePromise = null;
    this.chain = Promise.resolve();
    if (wasCanvas) this.replaceCanvas();
    let lastErr = null;
    for (const waitMs of RECOVERY_WAITS_MS) {
      if (waitMs) await new Promise((r) => setTimeout(r, waitMs));
      try {
        await this.createDevice();
        lastErr = null;
        break;
      } catch (e) {
        lastErr = e;
      }
    }
    if (lastErr) {
      this.messages.fatal("error", "The GPU device was lost", `${why}; a new one could not be created: ${errText(lastErr)}`);
      return;
    }
    this.messages.notice("gpu", null); // the old pipeline's "device lost" message
    this.messages.notice("gpu-recovered", `The GPU device was lost (${why}). Restarted the GPU pipeline` +
      (wasCanvas ? ", drawing through an offscreen read-back (slower)." : "."));
    this.onRecovered();
  }

  /** Run GPU work in order (frame uploads, renders, captures, read-backs never interleave). */
  enqueue(fn) {
    const p = this.chain.then(fn);
    this.chain = p.catch(() => {});
    return p;
  }

  /** The pipeline for a stream header's layout (a new one when the layout changes). A
   * switch to a rung of the same ladder with another tile size (a half-resolution rung,
   * docs/FORMAT.md 5.3) needs a new pipeline but is the same scene: the camera stays. */
  ensurePipeline(h) {
    const key = JSON.stringify([h.views, h.tile_width, h.tile_height, h.fold]);
    if (key === this.pipelineKey && this.pipelinePromise) return this.pipelinePromise;
    this.pipelineKey = key;
    const ladder = h.extra && Array.isArray(h.extra.ladder) ? JSON.stringify([h.views, h.extra.ladder]) : null;
    const sameScene = ladder !== null && ladder === this.ladderKey;
    this.ladderKey = ladder;
    const old = this.pipeline;
    this.pipeline = null;
    if (!sameScene) this.onLayout();
    this.pipelinePromise = this.enqueue(async () => {
      if (old) {
        try { old.destroy(); } catch (_) { /* already gone */ }
      }
      const p = await createSplatPipeline({
        device: this.device, canvas: this.canvas(), present: this.present === "canvas" ? "webgpu" : "2d", views: h.views,
        tileWidth: h.tile_width, tileHeight: h.tile_height, fold: h.fold, background: this.config.background,
        shaderBase: this.config.shaders ? new URL(this.config.shaders, location.href).href : undefined,
        onMessage: (text) => this.messages.notice("gpu", text),
      });
      if (this.pipelineKey === key) this.pipeline = p;
      return p;
    }).catch((e) => {
      this.messages.fatal("error", "The GPU pipeline could not be created", errText(e));
      throw e;
    });
    this.pipelinePromise.then(() => this.onReady(), () => {});
    return this.pipelinePromise;
  }

  close() {
    this.closed = true;
  }
}
