// The render loop: the newest decoded frame goes to the GPU at the next animation frame, the
// picture is drawn again when the camera moves, and callers can wait for a frame (and hold
// it on screen: waitForFrame(i, {hold: true}), release()).
//
// Frames that arrive faster than they are drawn replace each other (state.framesDropped);
// fps counts the new frames actually presented (stats.js FpsMeter), and each presented frame
// is a glass-to-glass latency sample (stats.js GlassToGlass).
//
// While the stream's sound plays (audio.js), a frame waits until the sound captured with
// it is heard (app.audio.dueAt), so picture and sound of one instant come out together;
// every presented frame is then an A/V offset sample (state.avOffsetMs: presented minus
// heard; > 0 the picture late, the sound early).

import { FpsMeter } from "./stats.js";

const PRESENT_EARLY_MS = 8; // a frame waiting for its sound is released this much early at first (then: measured)
const MAX_EARLY_MS = 250;
const MAX_WAITING = 90; // frames held for the sound at most (3 s at 30 fps)
const MAX_AV_SAMPLES = 600;
const AV_WINDOW = 15; // frames whose median lateness at the gate decides whether the sound must wait
const AV_RETARD_MS = 10; // frames reaching the gate later than this (median) delay the sound

/** Call fn once at the next animation frame, or after fallbackMs where the page gets none (a
 * hidden or throttled tab still shows frames, just later): whichever comes first cancels the
 * other. Returns cancel(). */
export function nextFrame(fn, fallbackMs = 100) {
  let done = false;
  let raf = 0;
  let timer = 0;
  const cancel = () => {
    done = true;
    cancelAnimationFrame(raf);
    clearTimeout(timer);
  };
  const fire = () => {
    if (done) return;
    cancel();
    fn();
  };
  raf = requestAnimationFrame(fire);
  timer = setTimeout(fire, fallbackMs);
  return cancel;
}

export class RenderLoop {
  /** app: the ViewerApp (its gpu, cam, stereo, state, ui, frameStats, quality). */
  constructor(app) {
    this.app = app;
    this.latest = null; // newest complete frame not yet shown
    this.current = null; // meta of the frame on screen
    this.lastFrame = null; // the frame on screen (drawn again on a new device)
    this.dirty = false;
    this.cancelScheduled = null;
    this.rendering = false;
    this.waiters = [];
    this.holdAt = null;
    this.fps = new FpsMeter();
    this.closed = false;
    this.waiting = []; // [{frame, due}]: frames held until their sound is heard
    this.waitTimer = 0;
    this.presented = []; // {frameIndex, captureTs, presentedAt, heardAt}: the last MAX_AV_SAMPLES
    this.earlyMs = PRESENT_EARLY_MS; // release -> on screen, measured (a frame is released that early)
    this.lateness = []; // how late frames reached the gate, ms (<= 0: in time)
  }

  /** A complete frame out of the decoder. */
  push(frame) {
    const audio = this.app.audio;
    const due = audio ? audio.dueAt(frame.meta && frame.meta.timestamp) : null;
    const now = performance.now();
    if (due !== null) this.noteLateness(now + this.earlyMs - due);
    if (due !== null && due > now + this.earlyMs && due < now + 2000 && this.waiting.length < MAX_WAITING) {
      this.waiting.push({ frame, due });
      this.armWaiting();
      return;
    }
    this.show(frame);
  }

  /** Frames that reach the gate after their release time (decoding takes longer than the
   * sound's lead): past AV_RETARD_MS (median of AV_WINDOW), the sound waits for them. */
  noteLateness(ms) {
    this.lateness.push(ms);
    if (this.lateness.length < AV_WINDOW) return;
    const sorted = this.lateness.slice().sort((a, b) => a - b);
    this.lateness = [];
    const median = sorted[sorted.length >> 1];
    if (median > AV_RETARD_MS) this.app.audio.retard(median + AV_RETARD_MS);
  }

  show(frame) {
    if (frame.meta) frame.meta.releasedAt = performance.now();
    if (this.latest) this.app.state.framesDropped++; // replaced before it was shown: dropped whole
    this.latest = frame;
    this.request();
  }

  /** Release the held frames whose sound is (nearly) heard: the newest of them is shown. */
  armWaiting() {
    if (this.waitTimer || !this.waiting.length) return;
    const delay = Math.max(0, this.waiting[0].due - performance.now() - this.earlyMs);
    this.waitTimer = setTimeout(() => {
      this.waitTimer = 0;
      const now = performance.now();
      let due = null;
      while (this.waiting.length && this.waiting[0].due <= now + this.earlyMs) due = this.waiting.shift();
      if (due) this.show(due.frame);
      this.armWaiting();
    }, delay);
  }

  /** Draw again at the next animation frame (after the picture in flight, if any). */
  request() {
    this.dirty = true;
    if (this.cancelScheduled || this.rendering) return; // the tick in flight looks at `dirty` when it ends
    this.cancelScheduled = nextFrame(() => {
      this.cancelScheduled = null;
      this.rendering = true;
      this.app.gpu.enqueue(() => this.tick()).catch((e) => {
        console.error("tele360: render failed:", e);
        this.app.state.lastError = `render: ${e && e.message ? e.message : e}`;
      }).finally(() => {
        this.rendering = false;
        if ((this.dirty || this.latest) && this.app.gpu.pipeline && !this.closed) this.request();
      });
    });
  }

  /** The device was replaced: show the frame that was on screen again. */
  redrawLast() {
    if (!this.latest && this.lastFrame) this.latest = this.lastFrame;
  }

  async tick() {
    const app = this.app;
    const p = app.gpu.pipeline;
    if (!p) return;
    const s = app.state;
    let shown = null;
    if (this.latest && !s.held) {
      const m = this.latest;
      this.latest = null;
      if (m.type === "planes") await p.setPlanes(m.msb, m.lsb, m.meta);
      else await p.setDecoded({ count: m.count, maskBits: m.maskBits, planes: m.planes }, m.meta);
      app.frameStats.onReassembled(p.stats.setMs);
      this.current = m.meta;
      this.lastFrame = m;
      app.learnStreamCameras(m.meta);
      shown = m.meta;
      this.dirty = true;
    }
    if (!this.dirty || !this.current) return;
    this.dirty = false;
    const cam = app.cameraJson();
    if (cam) await this.draw(p, cam, shown);
    if (!shown) return;
    if (Number.isFinite(p.stats.count)) s.gaussians = p.stats.count;
    s.frameIndex = shown.frameIndex;
    s.framesShown++;
    app.ui.setFrame(shown.frameIndex, s.framesShown);
    app.onFrameShown(shown);
    if (this.holdAt !== null && shown.frameIndex === this.holdAt) {
      s.held = true;
      this.holdAt = null;
    }
    this.resolveWaiters(shown);
  }

  /** Draw the current frame (mono, the two stereo eyes or the quilt's tiles), timing its GPU work for the
   * overlay (stats.js) and the automatic render scale (quality.js); a new frame counts for
   * fps once it is presented. */
  async draw(p, cam, shown) {
    const app = this.app;
    // the previous read-back present must finish first (its canvas write), and timing
    // needs the queue idle
    if (p.lastPresented) await p.lastPresented;
    await app.gpu.device.queue.onSubmittedWorkDone();
    const views = app.quilt ? app.quilt.views(cam) : app.stereo.mode ? app.eyeViews(cam) : null; // quilt tiles
    const budget = app.config.frameBudgetMs || 1000 / Math.max(1, (app.state.header && app.state.header.fps) || 30);
    const onTimes = (t) => {
      app.frameStats.onDrawn(t, shown);
      if (app.quality.observe(t.sort + t.draw, budget)) app.resizeCanvas();
    };
    // present "2d" (read-back mode): the pipeline renders offscreen and puts the pixels
    // into the canvas's 2D context itself; lastPresented resolves to that time (null when
    // the read-back failed, and at once for the WebGPU canvas)
    const drawn = p.render(cam, { views, onTimes });
    if (drawn && shown) {
      const readback = app.gpu.present === "readback";
      p.lastPresented.then((t) => {
        if (t === null && readback) return;
        const at = t ?? performance.now();
        this.fps.onPresented(at);
        app.frameStats.onPresented(shown, at); // glass-to-glass latency
        this.notePresented(shown, at);
      });
    }
  }

  /** A/V sync: when the frame came on screen against when its sound is heard. */
  notePresented(meta, at) {
    const heard = this.app.audio ? this.app.audio.dueAt(meta.timestamp) : null;
    this.presented.push({ frameIndex: meta.frameIndex, captureTs: meta.timestamp, presentedAt: at, heardAt: heard });
    if (this.presented.length > MAX_AV_SAMPLES) this.presented.shift();
    if (heard === null) return;
    this.app.state.avOffsetMs = Math.round(at - heard);
    if (Number.isFinite(meta.releasedAt)) {  // how long a released frame takes to the screen: release that early
      const took = Math.min(MAX_EARLY_MS, Math.max(0, at - meta.releasedAt));
      this.earlyMs += 0.1 * (took - this.earlyMs);
    }
  }

  resolveWaiters(meta) {
    const s = this.app.state;
    const info = { frameIndex: meta.frameIndex, framesShown: s.framesShown, keyframe: meta.keyframe, gaussians: s.gaussians };
    this.waiters = this.waiters.filter((w) => {
      if (w.index === null || w.index === undefined ? s.framesShown >= w.shownTarget : meta.frameIndex === w.index) {
        clearTimeout(w.timer);
        w.resolve(info);
        return false;
      }
      return true;
    });
  }

  waitForFrame(index = null, { timeoutMs = 60000, hold = false } = {}) {
    const s = this.app.state;
    if (hold) {
      if (index === null || index === undefined) return Promise.reject(new Error("waitForFrame(null, {hold: true}): give a frame index"));
      s.held = false;
      this.holdAt = index;
    }
    if (index !== null && index !== undefined && this.current && this.current.frameIndex === index && (!hold || s.held)) {
      return Promise.resolve({ frameIndex: index, framesShown: s.framesShown, gaussians: s.gaussians });
    }
    return new Promise((resolve, reject) => {
      const w = { index, shownTarget: s.framesShown + 1, resolve, reject };
      w.timer = setTimeout(() => {
        this.waiters = this.waiters.filter((x) => x !== w);
        reject(new Error(`waitForFrame(${index}): not shown within ${timeoutMs} ms (last shown ${s.frameIndex})`));
      }, timeoutMs);
      this.waiters.push(w);
    });
  }

  hold() {
    this.app.state.held = true;
  }

  release() {
    this.app.state.held = false;
    this.holdAt = null;
    this.fps.reset(); // the held time is no frame rate
    this.request();
  }

  close() {
    this.closed = true;
    clearTimeout(this.waitTimer);
    if (this.cancelScheduled) this.cancelScheduled();
    this.cancelScheduled = null;
  }
}
