// Render resolution (docs/BROWSER.md "Quality"):
//
//   canvas pixels = CSS size x min(devicePixelRatio, dprCap) x scale
//
// dprCap defaults to 1.5 on touch devices (tablets with ratios of 2-3 are fill-bound) and 2
// elsewhere; scale (0.25..1) defaults to 1. With auto on, the scale follows the GPU frame
// time (preprocess + sort + draw of the pictures drawn, a moving mean of AUTO_WINDOW): above
// the budget (one stream frame period, 33 ms at 30 fps) it steps down by STEP (not below
// MIN_AUTO_SCALE, at most every AUTO_HOLD_MS), under UP_FRACTION of the budget it steps
// back up towards 1. Auto is on by default except in headless Chromium (SwiftShader is a
// CPU: it would always step down, and tests compare pictures at the canvas size).
// URL: ?scale=S (fixed scale, auto off), ?dpr=CAP, ?autoscale=0|1.

export const STEP = 0.85;
export const MIN_AUTO_SCALE = 0.5;
export const MIN_SCALE = 0.25;
export const AUTO_WINDOW = 12;
export const AUTO_HOLD_MS = 2000;
export const UP_FRACTION = 0.5;

export function isTouchDevice() {
  try {
    if (typeof matchMedia === "function" && matchMedia("(pointer: coarse)").matches) return true;
  } catch (_) { /* no matchMedia */ }
  return (navigator.maxTouchPoints || 0) > 0;
}

export function defaultDprCap() {
  return isTouchDevice() ? 1.5 : 2;
}

const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));

export class Quality {
  constructor({ scale = null, dprCap = null, auto = null } = {}) {
    this.dprCap = Number.isFinite(dprCap) && dprCap > 0 ? dprCap : defaultDprCap();
    this.fixedScale = Number.isFinite(scale) && scale > 0;
    this.scale = this.fixedScale ? clamp(scale, MIN_SCALE, 1) : 1;
    const headless = /HeadlessChrome/.test(navigator.userAgent);
    this.auto = auto === null || auto === undefined ? !this.fixedScale && !headless : !!auto;
    this.samples = [];
    this.lastChange = 0;
    this.changes = 0;
  }

  /** Canvas size in pixels for a CSS size (and the device's pixel ratio). */
  size(cssWidth, cssHeight, devicePixelRatio = window.devicePixelRatio || 1, maxDim = 4096) {
    const k = Math.min(devicePixelRatio, this.dprCap) * this.scale;
    return [clamp(Math.round(cssWidth * k), 1, maxDim), clamp(Math.round(cssHeight * k), 1, maxDim)];
  }

  setScale(s) {
    this.scale = clamp(Number(s), MIN_SCALE, 1);
    this.samples = [];
  }

  setDprCap(c) {
    this.dprCap = clamp(Number(c), 0.5, 4);
    this.samples = [];
  }

  setAuto(on) {
    this.auto = !!on;
    this.samples = [];
  }

  /** A picture's GPU frame time; true when the scale changed (resize the canvas). */
  observe(frameMs, budgetMs, now = performance.now()) {
    if (!this.auto || !Number.isFinite(frameMs)) return false;
    this.samples.push(frameMs);
    if (this.samples.length > AUTO_WINDOW) this.samples.shift();
    if (this.samples.length < AUTO_WINDOW || now - this.lastChange < AUTO_HOLD_MS) return false;
    const m = this.samples.reduce((a, b) => a + b, 0) / this.samples.length;
    let next = this.scale;
    if (m > budgetMs && this.scale > MIN_AUTO_SCALE) next = Math.max(MIN_AUTO_SCALE, this.scale * STEP);
    else if (m < UP_FRACTION * budgetMs && this.scale < 1) next = Math.min(1, this.scale / STEP);
    if (Math.abs(next - this.scale) < 1e-3) return false;
    this.scale = Math.round(next * 1000) / 1000;
    this.samples = [];
    this.lastChange = now;
    this.changes++;
    return true;
  }

  describe() {
    return { scale: this.scale, dprCap: this.dprCap, auto: this.auto, changes: this.changes };
  }
}
