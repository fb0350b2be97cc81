// The browser viewer's GPU pipeline, one facade over the passes (web/gpu/README.md):
//   reassemble (planes or server-decoded record -> codes + float Gaussians)
//   -> preprocess (project, cull, sort keys) -> sort (far to near: GPU radix sort, or a JS
//   counting sort on CPU adapters, sort_backend.js) -> draw (one
//   quad per splat, non-instanced drawIndirect, premultiplied blending into a float target) -> composite.
// Mirrors the Python viewer (viewer_py/decode/reassemble.py, viewer_py/render/gl_renderer.py):
// the same frame and camera give the same picture (tests/test_browser_gpu.py: PSNR >= 35 dB).
//
//   const r = await createSplatPipeline({device, canvas, views, tileWidth, tileHeight, fold, background});
//   await r.setPlanes(msbU8, [lsbY, lsbU, lsbV], {frameIndex, ranges, cameras});
//   await r.setDecoded({count, maskBits, planes}, {frameIndex, ranges, cameras});
//   r.render(cameraJSON);                       // to the canvas (if any)
//   const url = await r.capture(cameraJSON, w, h);   // PNG data URL, offscreen
//   const codes = await r.readbackCodes();
//   const t = await r.timeStages(10, cameraJSON);
//   r.stats  // {count, drawn, total, capacity, maxGaussians, capped, message, frameIndex, ...}
import { cameraFromJSON, resized } from '../camera.js';
import { createDevice, planCapacity } from './device.js';
import { SPLAT_VEC4 } from './constants.js';
import { Preprocessor } from './preprocess.js';
import { Reassembler } from './reassemble.js';
import { SplatDrawer } from './render.js';
import { RadixSort } from './sort.js';
import { DrawSorter, resolveSortBackend, SORT_BACKENDS } from './sort_backend.js';
import { GpuTimer } from './timing.js';
import { readBuffer, roundUp } from './util.js';

const DEFAULT_INITIAL_CAPACITY = 1 << 18;
const FRAME_STAGES = ['preprocess', 'sort', 'draw', 'composite'];

export async function createSplatPipeline(options) {
  const p = new SplatPipeline(options);
  await p._init();
  return p;
}

export class SplatPipeline {
  /** options: {device?, canvas?, views, tileWidth, tileHeight, fold = true,
   *  background = [0,0,0] (rgb in [0,1]), shaderBase?, maxGaussians?, memoryBudget? (bytes),
   *  initialCapacity?, onMessage?(text), present = 'auto' | 'webgpu' | '2d',
   *  sortBackend = 'auto' | 'gpu' | 'cpu' (sort_backend.js; 'auto': 'cpu' on CPU adapters),
   *  rejected = 'auto' | 'discard' | 'zero' (how the splat shader drops a pixel, render.js;
   *  the same pixels either way; 'auto': 'zero' on CPU adapters) } */
  constructor(options) {
    const { views, tileWidth, tileHeight } = options;
    if (!(views >= 1 && views <= 64 && tileWidth >= 1 && tileHeight >= 1)) {
      throw new Error(`createSplatPipeline: need views (1..64), tileWidth, tileHeight; got ${views}, ${tileWidth}, ${tileHeight}`);
    }
    if (options.sortBackend !== undefined && !SORT_BACKENDS.includes(options.sortBackend)) {
      throw new Error(`createSplatPipeline: sortBackend 'auto', 'gpu' or 'cpu', not ${JSON.stringify(options.sortBackend)}`);
    }
    this.options = options;
    this.device = options.device ?? null;
    this.canvas = options.canvas ?? null;
    this.views = views;
    this.tileWidth = tileWidth;
    this.tileHeight = tileHeight;
    this.fold = options.fold ?? true;
    this.background = Float32Array.from(options.background ?? [0, 0, 0]);
    this.count = 0;
    this.meta = null;
    this.generation = 0;
    this._chain = Promise.resolve();
    this.stats = {
      count: 0, drawn: 0, total: 0, capacity: 0, maxGaussians: 0, capped: false, message: '', frameIndex: -1,
      setMs: 0, plan: null, accumFormat: null,
    };
  }

  async _init() {
    const o = this.options;
    if (!this.device) ({ device: this.device } = await createDevice({ onError: (m) => this._message(m) }));
    const device = this.device;
    device.lost?.then((info) => {
      this.stats.lost = true;
      this._message(`WebGPU device lost (${info.reason || 'unknown'}): ${info.message}; reload the page`);
    });
    this.sortBackend = resolveSortBackend(device, o.sortBackend);
    this.stats.sortBackend = this.sortBackend;
    this.plan = planCapacity(device, this, { memoryBudget: o.memoryBudget ?? Infinity });
    this.maxGaussians = Math.max(1, Math.min(this.plan.maxGaussians, o.maxGaussians ?? Infinity));
    if (!this.plan.canvasesFit) throw new Error(this.plan.message);
    const cap = Math.min(this.maxGaussians, this.plan.pixels, o.initialCapacity ?? DEFAULT_INITIAL_CAPACITY);
    const base = o.shaderBase;
    const [reasm, pre, sortModules, drawer] = await Promise.all([
      Reassembler.create(device, { views: this.views, tileWidth: this.tileWidth, tileHeight: this.tileHeight, fold: this.fold, capacity: cap, shaderBase: base }),
      Preprocessor.create(device, base), RadixSort.loadModules(device, base), SplatDrawer.create(device, base, o.accumFormat, o.rejected)]);
    this.reasm = reasm;
    this.pre = pre;
    this.sortModules = sortModules;
    this.drawer = drawer;
    this.drawArgs = device.createBuffer({
      label: 'draw args', size: 16,
      usage: GPUBufferUsage.STORAGE | GPUBufferUsage.INDIRECT | GPUBufferUsage.COPY_DST | GPUBufferUsage.COPY_SRC,
    });
    device.queue.writeBuffer(this.drawArgs, 0, new Uint32Array([4, 0, 0, 0]));
    this.drawnStaging = device.createBuffer({ size: 16, usage: GPUBufferUsage.COPY_DST | GPUBufferUsage.MAP_READ });
    this.drawnBusy = false;
    this.timer = new GpuTimer(device);
    this.stats.timestampQuery = this.timer.enabled;
    this._allocate(cap);
    if (this.canvas) {
      this.presentMode = resolvePresentMode(o.present);
      if (this.presentMode === 'webgpu') {
        this.context = this.canvas.getContext('webgpu');
        this.canvasFormat = navigator.gpu.getPreferredCanvasFormat();
        // COPY_DST: with the CPU sort the frame is composited offscreen and copied in (render)
        this.context.configure({ device, format: this.canvasFormat, alphaMode: 'opaque',
          usage: GPUTextureUsage.RENDER_ATTACHMENT | GPUTextureUsage.COPY_DST });
      } else {
        this.context = this.canvas.getContext('2d');
      }
      this.presentBusy = false;
      this.stats.present = this.presentMode;
    }
    Object.assign(this.stats, { maxGaussians: this.maxGaussians, plan: this.plan, accumFormat: drawer.accumFormat, rejected: drawer.rejected });
    if (this.plan.message) console.info(`tele360 GPU: ${this.plan.message}`);
  }

  _allocate(capacity) {
    this.capacity = capacity;
    this.reasm.setCapacity(capacity);
    this.pre.setCapacity(capacity);
    this.drawer.ensureIndices(capacity);
    this.sorter?.destroy();
    this.sorter = new DrawSorter(this.device, this.sortModules, capacity, { depthRange: this.pre.depthRange, backend: this.sortBackend });
    this.pre.bind({ gauss: this.reasm.gauss, total: this.reasm.total, keys: this.sorter.keys, values: this.sorter.values, drawArgs: this.drawArgs });
    this.generation++;
    this.stats.capacity = capacity;
  }

  /** Make room for `needed` Gaussians (up to maxGaussians); true if it reallocated. */
  _ensureCapacity(needed) {
    const want = Math.min(this.maxGaussians, needed);
    if (want <= this.capacity) return false;
    // 25% headroom: the next frames of a stream hold a few more Gaussians, and each growth
    // reallocates and reassembles the frame again
    const limit = Math.min(this.maxGaussians, this.plan.pixels ?? Infinity);
    const grown = Math.min(limit, Math.max(roundUp(Math.ceil(want * 1.25), 1024), Math.ceil(this.capacity * 1.5)));
    this._allocate(grown);
    return true;
  }

  _enqueue(fn) {
    const p = this._chain.then(fn);
    this._chain = p.catch(() => {});
    return p;
  }

  _message(text) {
    this.stats.message = text;
    if (this.options.onMessage) { this.options.onMessage(text); return; }
    console.warn(`tele360 GPU: ${text}`);
    const parent = this.canvas?.parentElement;
    if (parent && typeof document !== 'undefined') {
      let el = parent.querySelector(':scope > .tele360-gpu-message');
      if (!el) {
        el = document.createElement('div');
        el.className = 'tele360-gpu-message';
        el.style.cssText = 'position:absolute;left:8px;bottom:8px;padding:4px 8px;background:#a00c;color:#fff;font:12px sans-serif;border-radius:4px;pointer-events:none';
        parent.appendChild(el);
      }
      el.textContent = text;
      el.hidden = !text;
    }
  }

  _setMeta(meta) {
    if (!meta || !meta.ranges || meta.ranges.length < 8) throw new Error('meta.ranges: need Float32Array(8) (pos_min xyz, pos_max xyz, log_scale_min, log_scale_max)');
    const r = Array.from(meta.ranges).slice(0, 8);
    if (!r.every(Number.isFinite) || r[3] <= r[0] || r[4] <= r[1] || r[5] <= r[2] || r[7] <= r[6]) {
      throw new Error(`meta.ranges are not finite or inverted: ${r}`);
    }
    this.meta = meta;
    this.reasm.setRanges(meta.ranges);
    this.stats.frameIndex = meta.frameIndex ?? -1;
  }

  _setCount(total) {
    const wasCapped = this.stats.capped;
    this.count = Math.min(total, this.capacity);
    const capped = total > this.count;
    Object.assign(this.stats, { count: this.count, total, capped });
    if (capped) {
      this._message(`frame ${this.stats.frameIndex}: ${total.toLocaleString()} Gaussians, this GPU draws at most `
        + `${this.count.toLocaleString()} (buffer limits): the rest are not shown`);
    } else if (wasCapped) {
      this._message('');
    }
  }

  _reassemble() {
    const enc = this.device.createCommandEncoder({ label: 'reassemble' });
    this.reasm.encode(enc, this.timer.passWrites('reassemble'));
    this.timer.resolve(enc);
    this.device.queue.submit([enc.finish()]);
    this.timer.collect(this.stats);
  }

  /** Locally decoded planes: msb Uint8Array (3H x N*W), lsb [Y, U, V] (5H x N*W each; or one
   *  array of the three), meta {frameIndex, ranges, cameras, msbStride?, lsbStride?}.
   *  Resolves to stats once the Gaussian count is known (the GPU count is read back). */
  setPlanes(msb, lsb, meta) {
    return this._enqueue(async () => {
      const t0 = performance.now();
      this._setMeta(meta);
      this.reasm.uploadPlanes(msb, lsb, { msbStride: meta.msbStride, lsbStride: meta.lsbStride });
      this._reassemble();
      let total = await this.reasm.readCount();
      if (total > this.capacity && this._ensureCapacity(total)) {
        this._reassemble(); // the planes are still on the GPU: redo with room for all
        total = await this.reasm.readCount();
      }
      this._setCount(total);
      this.stats.setMs = performance.now() - t0;
      return this.stats;
    });
  }

  /** A server-decoded record (FORMAT.md 5.1): {count, maskBits: Uint8Array, planes:
   *  Uint8Array(17 * count)}, meta as setPlanes. */
  setDecoded({ count, maskBits, planes }, meta) {
    return this._enqueue(async () => {
      const t0 = performance.now();
      this._setMeta(meta);
      this._ensureCapacity(count);
      this.reasm.uploadDecoded(count, maskBits, planes);
      this._reassemble();
      this._setCount(count);
      this.stats.setMs = performance.now() - t0;
      return this.stats;
    });
  }

  setBackground(rgb) { this.background = Float32Array.from(rgb); }

  _camera(camera, width, height) {
    let cam = cameraFromJSON(camera);
    if (width !== undefined && height !== undefined && (cam.width !== width || cam.height !== height)) {
      cam = resized(cam, width, height);
    }
    this.lastCamera = cam;
    return cam;
  }

  /** The frame graph, the one place that knows the sequence preprocess -> sort -> draw ->
   *  composite: {name: (encoder) => void} for `cam`, into accumulation target `t`, composited
   *  into `out` ({view, format, x, load, outWidth, outHeight}; null: no composite), plus
   *  `sorted()`: what must happen after the sort's submission before the draw is recorded
   *  (the CPU backend's read-back, JS sort and upload: a promise; null for the GPU sort).
   *  Callers run the stages they need with _runStages. The preprocess writes its camera with
   *  queue.writeBuffer: one camera per submission. */
  _frameStages(cam, t, out = null) {
    const n = this.count;
    const ts = (name) => this.timer.passWrites(name);
    return {
      preprocess: (enc) => { enc.clearBuffer(this.drawArgs, 4, 4); this.pre.encode(enc, cam, n, ts('preprocess')); },
      sort: (enc) => this.sorter.encode(enc, n, this.sorter.async ? undefined : ts('sort')),
      draw: (enc) => this.drawer.encodeSplats(enc, t, {
        order: this.sorter.values, splats: this.pre.splats, drawArgs: n ? this.drawArgs : null, generation: this.generation,
        bounds: this.pre.bounds,
      }, this.background, ts('draw')),
      composite: out ? (enc) => this.drawer.encodeComposite(enc, t, out.view, out.format, this.background, { ...out, bounds: this.pre.bounds }) : () => {},
      sorted: () => this.sorter.finish(),
    };
  }

  /** Record and submit the stages `names` (in order) of `stages` (_frameStages). With the
   *  CPU sort (or `split`) the submission ends after 'sort'; the rest is recorded once
   *  stages.sorted() is done, then afterSort() runs (timing marks). last(enc): recorded into
   *  the final encoder (copies, timer.resolve). Returns null when everything was submitted
   *  before it returned (GPU sort: callers stay synchronous), else a promise of that. */
  _runStages(stages, names, { label = 'frame', split = false, afterSort, last } = {}) {
    const q = this.device.queue;
    const cut = names.indexOf('sort') + 1;
    const splits = cut > 0 && (split || this.sorter.async);
    const record = (part, suffix) => {
      const enc = this.device.createCommandEncoder({ label: label + suffix });
      for (const name of part) stages[name](enc);
      return enc;
    };
    if (!splits) {
      const enc = record(names, '');
      last?.(enc);
      q.submit([enc.finish()]);
      return null;
    }
    q.submit([record(names.slice(0, cut), ': to the sort').finish()]);
    const rest = () => {
      afterSort?.();
      const enc = record(names.slice(cut), ': after the sort');
      last?.(enc);
      q.submit([enc.finish()]);
    };
    const done = stages.sorted();
    if (!done) { rest(); return null; }
    return done.then(rest);
  }

  /** One view's preprocess + sort + splat draw into the offscreen target `t`, for callers
   *  that composite it themselves (web/xr.js eyes, benchmarks/bench_quilt.py). They record
   *  into their own encoder and cannot wait, so this always uses the GPU radix sort (the
   *  CPU backend's keys and order are the same buffers; sort_backend.js encodeGpu). */
  encodeView(enc, cam, t) {
    const stages = this._frameStages(cam, t);
    stages.sort = (e) => this.sorter.encodeGpu(e, this.count, this.timer.passWrites('sort'));
    for (const name of ['preprocess', 'sort', 'draw']) stages[name](enc);
  }

  /** Draw the current frame for `camera` (camera.js JSON) into the canvas (its size wins:
   *  the camera is resized to it, fov_y kept). No canvas, or a frame still in flight (2d
   *  read-back or CPU sort): does nothing, returns false (stats.dropped counts those).
   *  opts.views: [{camera, x, width}] draws several cameras side by side instead (each
   *  resized to width x canvas height, at column x: the viewer's stereo mode; or
   *  [{camera, x, y, width, height}]: a light-field quilt's tiles, web/app/quilt.js).
   *  opts.onTimes(t): time the GPU work of this frame: the preprocess + sort and the draw
   *  (splats + composite, + the copy in 2d mode) go in separate submissions, each followed
   *  by queue.onSubmittedWorkDone(); t = {sort, draw, present (2d: map + putImageData),
   *  total} in ms, wall clock from the first submission (call it with the queue idle).
   *  With the GPU sort everything is submitted before render returns; with the CPU sort the
   *  frame waits for the sort (it runs in the internal chain, after pending setPlanes /
   *  captures). Either way this.lastPresented resolves once the picture is on the canvas
   *  (2d: to that time; null when it failed, or with a WebGPU canvas). */
  render(camera, opts = {}) {
    if (!this.context) return false;
    if (this.presentBusy) { this.stats.dropped = (this.stats.dropped ?? 0) + 1; return false; }
    const is2d = this.presentMode === '2d';
    // composite offscreen where the frame is finished after an await (2d read-back; the
    // CPU sort, whose canvas texture is taken and filled in the task of the last submission)
    const offscreen = is2d || this.sorter.async;
    if (offscreen) this.presentBusy = true;
    if (!this.sorter.async) {
      this.lastPresented = this._renderFrame(camera, opts, offscreen).presented;
      return true;
    }
    const frame = this._enqueue(() => this._renderFrame(camera, opts, offscreen).submitted);
    this.lastPresented = frame.then((f) => f.presented, (e) => {
      this.presentBusy = false;
      this._message(`render failed: ${e?.message ?? e}`);
      return null;
    });
    return true;
  }

  /** render()'s work: {submitted: null | promise of {presented} (after the last submission),
   *  presented: (GPU sort) promise of the present time}. */
  _renderFrame(camera, opts, offscreen) {
    const w = this.canvas.width, h = this.canvas.height;
    const views = opts.views ?? [{ camera, x: 0, width: w }];
    const is2d = this.presentMode === '2d';
    let outView, format;
    if (offscreen) {
      format = is2d ? 'rgba8unorm' : this.canvasFormat;
      if (!this.presentTex || this.presentTex.width !== w || this.presentTex.height !== h || this.presentTex.format !== format) {
        this.presentTex?.destroy();
        this.presentTex = this.device.createTexture({
          size: [w, h], format, usage: GPUTextureUsage.RENDER_ATTACHMENT | GPUTextureUsage.COPY_SRC,
        });
      }
      outView = this.presentTex.createView();
    } else {
      outView = this.context.getCurrentTexture().createView();
      format = this.canvasFormat;
    }
    const q = this.device.queue;
    const timed = typeof opts.onTimes === 'function';
    const t0 = performance.now();
    const marks = { sort: [], draw: [] };
    let staging = null, bytesPerRow = 0, track = false;
    const last = (enc) => { // the last view's final encoder
      if (is2d) {
        bytesPerRow = roundUp(w * 4, 256);
        staging = this.device.createBuffer({ size: bytesPerRow * h + 16, usage: GPUBufferUsage.COPY_DST | GPUBufferUsage.MAP_READ });
        enc.copyTextureToBuffer({ texture: this.presentTex }, { buffer: staging, bytesPerRow, rowsPerImage: h }, [w, h]);
        enc.copyBufferToBuffer(this.drawArgs, 0, staging, bytesPerRow * h, 16);
      } else if (offscreen) {
        enc.copyTextureToTexture({ texture: this.presentTex }, { texture: this.context.getCurrentTexture() }, [w, h]);
      }
      track = !is2d && !this.drawnBusy;
      if (track) enc.copyBufferToBuffer(this.drawArgs, 0, this.drawnStaging, 0, 16);
      this.timer.resolve(enc);
    };
    const view = (i) => {
      // one submission (at least) per view: the preprocess camera is a queue.writeBuffer
      const v = views[i];
      const vh = v.height ?? h; // quilt tiles (web/app/quilt.js): their own height and y
      const cam = this._camera(v.camera, v.width, vh);
      // two targets alternate: submissions run in order, so view i+2 may reuse view i's
      const t = this.drawer.target(v.width, vh, views.length > 1 ? `screen${i % 2}` : 'screen');
      const stages = this._frameStages(cam, t, { view: outView, format, x: v.x ?? 0, y: v.y ?? 0, load: i > 0, outWidth: w, outHeight: h });
      const isLast = i === views.length - 1;
      const ran = this._runStages(stages, FRAME_STAGES, {
        label: `frame view ${i}`, split: timed, last: isLast ? last : undefined,
        afterSort: timed ? () => marks.sort.push(q.onSubmittedWorkDone().then(() => performance.now())) : undefined,
      });
      const next = () => {
        if (timed) marks.draw.push(q.onSubmittedWorkDone().then(() => performance.now()));
        return isLast ? { presented: this._present(w, h, staging, bytesPerRow, track) } : view(i + 1);
      };
      return ran ? ran.then(next) : next();
    };
    const finish = ({ presented }) => {
      if (timed) this._reportTimes(opts.onTimes, t0, marks, presented, views.length);
      return { presented };
    };
    const r = view(0); // {presented}, or (CPU sort) a promise of it
    if (!(r instanceof Promise)) return { ...finish(r), submitted: null };
    return { submitted: r.then(finish), presented: null };
  }

  /** After a frame's last submission: timestamps, the drawn count, and in 2d mode the
   *  read-back into the canvas. Returns the promise of the present time (null: none). */
  _present(w, h, staging, bytesPerRow, track) {
    this.timer.collect(this.stats);
    if (track) {
      this.drawnBusy = true;
      this.drawnStaging.mapAsync(GPUMapMode.READ).then(() => {
        this.stats.drawn = new Uint32Array(this.drawnStaging.getMappedRange())[1];
        this.drawnStaging.unmap();
        this.drawnBusy = false;
      }, () => { this.drawnBusy = false; });
    }
    if (!staging) {
      this.presentBusy = false;
      return Promise.resolve(null);
    }
    return staging.mapAsync(GPUMapMode.READ).then(() => {
      const raw = new Uint8Array(staging.getMappedRange());
      const img = new ImageData(w, h);
      for (let y = 0; y < h; y++) img.data.set(raw.subarray(y * bytesPerRow, y * bytesPerRow + 4 * w), 4 * w * y);
      this.stats.drawn = new Uint32Array(raw.buffer, bytesPerRow * h, 4)[1];
      staging.unmap();
      staging.destroy();
      if (this.canvas.width === w && this.canvas.height === h) this.context.putImageData(img, 0, 0);
      this.presentBusy = false;
      return performance.now();
    }, () => { staging.destroy(); this.presentBusy = false; return null; });
  }

  /** render()'s onTimes: per view, sort = its submission up to the sorted order (preprocess +
   *  sort; the CPU sort's read-back, JS sort and upload included), draw = its draw submission. */
  _reportTimes(onTimes, t0, marks, presented, nViews) {
    Promise.all([Promise.all(marks.sort), Promise.all(marks.draw), presented]).then(([ts, td, tp]) => {
      let sort = 0, draw = 0, prev = t0;
      for (let i = 0; i < ts.length; i++) {
        sort += ts[i] - prev;
        draw += td[i] - ts[i];
        prev = td[i];
      }
      const end = td[td.length - 1];
      const present = tp ? tp - end : 0;
      onTimes({ sort, draw, present, total: (tp ?? end) - t0, views: nViews });
    }, () => {});
  }

  /** Offscreen render at width x height (default: the camera's size; a different size keeps
   *  fov_y) -> {width, height, rgba: Uint8ClampedArray (composited, 8-bit, alpha 255),
   *  accum: Float32Array (premultiplied rgb + coverage A before the background), drawn}.
   *  The composite and quantisation are gl_renderer.py's, in the same float32 order:
   *  out = C + (1 - A) bg, then clip(floor(out * 255 + 0.5)). */
  capturePixels(camera, width, height) {
    return this._enqueue(async () => {
      const cam = this._camera(camera, width, height);
      const w = cam.width, h = cam.height;
      const t = this.drawer.target(w, h, 'capture');
      const f32 = this.drawer.accumFormat === 'rgba32float';
      const bpp = f32 ? 16 : 8;
      const bytesPerRow = roundUp(w * bpp, 256);
      const staging = this.device.createBuffer({ size: bytesPerRow * h, usage: GPUBufferUsage.COPY_DST | GPUBufferUsage.MAP_READ });
      await this._runStages(this._frameStages(cam, t), ['preprocess', 'sort', 'draw'], {
        label: 'capture',
        last: (enc) => {
          enc.copyTextureToBuffer({ texture: t.texture }, { buffer: staging, bytesPerRow, rowsPerImage: h }, [w, h]);
          this.timer.resolve(enc);
        },
      });
      this.timer.collect(this.stats);
      const [, args] = await Promise.all([staging.mapAsync(GPUMapMode.READ), readBuffer(this.device, this.drawArgs, 16)]);
      const raw = staging.getMappedRange();
      const accum = new Float32Array(w * h * 4);
      for (let y = 0; y < h; y++) {
        const row = f32 ? new Float32Array(raw, y * bytesPerRow, w * 4) : halfToFloat(new Uint16Array(raw, y * bytesPerRow, w * 4));
        accum.set(row, y * w * 4);
      }
      staging.unmap();
      staging.destroy();
      this.stats.drawn = new Uint32Array(args)[1];
      return { width: w, height: h, rgba: compositeQuantize(accum, this.background), accum, drawn: this.stats.drawn };
    });
  }

  /** Offscreen render -> PNG data URL (what window.tele360.capture() returns). */
  async capture(camera, width, height) {
    const { width: w, height: h, rgba } = await this.capturePixels(camera, width, height);
    return encodePNG(rgba, w, h);
  }

  /** Integer codes of the current frame, compaction order (bit-exact parity with
   *  viewer_py's unpack_valid / reassemble_decoded). */
  readbackCodes() {
    return this._enqueue(() => this.reasm.readCodes(this.count));
  }

  /** Float32 Gaussians of the current frame (quantize.dequantize's formulas). */
  readbackGaussians() {
    return this._enqueue(() => this.reasm.readGaussians(this.count));
  }

  /** Run the preprocess for `camera` and read its outputs per Gaussian (projection.project's):
   *  {count, visible: Uint8Array, means: Float32Array(2n), radii, depths, conics (3n), drawn,
   *  order: Uint32Array (after the sort: the drawn Gaussians far to near), rects (4n: the
   *  quads' pixel edges x0, y0, x1, y1, preprocess.wgsl quad_edges), bounds ([x0, y0, x1, y1]:
   *  the drawn quads' bounds within the image, bounds_pass; zeros when none)}. Invisible rows
   *  hold unspecified values. */
  readbackProjected(camera, width, height) {
    return this._enqueue(async () => {
      const cam = this._camera(camera, width, height);
      const n = this.count;
      const stages = this._frameStages(cam, null);
      const enc = this.device.createCommandEncoder({ label: 'preprocess readback' });
      stages.preprocess(enc);
      this.device.queue.submit([enc.finish()]);
      const [sp, keys, args, bounds] = await Promise.all([
        readBuffer(this.device, this.pre.splats, n * SPLAT_VEC4 * 16), readBuffer(this.device, this.sorter.keys, n * 4),
        readBuffer(this.device, this.drawArgs, 16), readBuffer(this.device, this.pre.bounds, 16)]);
      await this._runStages(stages, ['sort'], { label: 'sort readback', last: (e) => this.timer.resolve(e) });
      this.timer.collect(this.stats);
      const drawn = new Uint32Array(args)[1];
      const order = new Uint32Array(await readBuffer(this.device, this.sorter.values, drawn * 4));
      const s = new Float32Array(sp);
      const k = new Uint32Array(keys);
      const out = {
        count: n, drawn, order, visible: new Uint8Array(n), means: new Float32Array(2 * n), radii: new Float32Array(n),
        depths: new Float32Array(n), conics: new Float32Array(3 * n), opacities: new Float32Array(n),
        rects: new Float32Array(4 * n), bounds: decodeBounds(new Uint32Array(bounds)),
      };
      for (let j = 0; j < n; j++) {
        out.visible[j] = k[n - 1 - j] !== 0 ? 1 : 0; // preprocess.wgsl: key 0 = not drawn
        const o = j * SPLAT_VEC4 * 4;
        out.means[2 * j] = s[o]; out.means[2 * j + 1] = s[o + 1];
        out.radii[j] = s[o + 2]; out.depths[j] = s[o + 3];
        out.conics.set(s.subarray(o + 4, o + 7), 3 * j);
        out.opacities[j] = s[o + 7];
        out.rects.set(s.subarray(o + 12, o + 16), 4 * j);
      }
      return out;
    });
  }

  /** The depth seen at pixel (u, v) (canvas pixels, x right, y down) for `camera`: the
   *  Gaussians covering that pixel are composited front to back with the renderer's alpha
   *  (min(0.99, opacity exp(power)), >= 1/255) and the depth (camera z) at which the
   *  accumulated alpha reaches 0.5 is returned as {depth, alpha (total coverage), count};
   *  null when the pixel's coverage stays under 0.5 (nothing solid there). */
  async pickDepth(camera, u, v, width, height) {
    const p = await this.readbackProjected(camera, width, height);
    const hits = [];
    for (let j = 0; j < p.count; j++) {
      if (!p.visible[j]) continue;
      const dx = p.means[2 * j] - u, dy = p.means[2 * j + 1] - v, r = p.radii[j];
      if (Math.abs(dx) > r || Math.abs(dy) > r) continue;
      const a = p.conics[3 * j], b = p.conics[3 * j + 1], c = p.conics[3 * j + 2];
      const power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy;
      if (power > 0) continue;
      const alpha = Math.min(0.99, p.opacities[j] * Math.exp(power));
      if (alpha >= 1 / 255) hits.push([p.depths[j], alpha]);
    }
    hits.sort((x, y) => x[0] - y[0]);
    let T = 1;
    for (const [z, alpha] of hits) {
      T *= 1 - alpha;
      if (1 - T >= 0.5) return { depth: z, alpha: 1 - hits.reduce((t, h) => t * (1 - h[1]), 1), count: hits.length };
    }
    return null;
  }

  /** Time per frame of each stage, ms: each stage is recorded nFrames times into one
   *  submission and timed with queue.onSubmittedWorkDone() (rAF is capped here); with the
   *  CPU sort, the stages that sort run frame by frame (the sort waits for its keys), and
   *  'sort' is the wall clock of the key copy, mapAsync, the JS sort and the order's upload.
   *  The camera defaults to the last one rendered or captured. Stages:
   *  reassemble (of the last uploaded frame), preprocess, sort, draw (splats + composite),
   *  frame (preprocess + sort + draw). `only`: a list of these names to time (default all).
   *  result.gpu: per-pass timestamp ms of one more frame where offered (no 'sort' with the
   *  CPU sort: result.sortCpu has the last timed sort's {readback, sort, upload, total} ms). */
  timeStages(nFrames = 10, camera = null, width, height, only = null) {
    return this._enqueue(async () => {
      if (!this.reasm.mode) throw new Error('timeStages: no frame uploaded');
      const cam = camera ? this._camera(camera, width, height) : this.lastCamera
        ?? this._camera({ rotation: [0, 0, 1, 0], center: [0, 1, 3], fov: [0.8, 0.8], width: 512, height: 512 });
      const dev = this.device;
      const t = this.drawer.target(cam.width, cam.height, 'bench');
      const out = dev.createTexture({ size: [cam.width, cam.height], format: 'rgba8unorm', usage: GPUTextureUsage.RENDER_ATTACHMENT });
      const outView = out.createView();
      const stages = {
        reassemble: (enc) => this.reasm.encode(enc, this.timer.passWrites('reassemble')),
        ...this._frameStages(cam, t, { view: outView, format: 'rgba8unorm' }),
      };
      const timed = {
        reassemble: ['reassemble'], preprocess: ['preprocess'], sort: ['sort'],
        draw: ['draw', 'composite'], // timed as one stage: splats + composite
        frame: FRAME_STAGES,
      };
      const runFrames = async (names, count, label) => {
        if (this.sorter.async && names.includes('sort')) {
          for (let i = 0; i < count; i++) await this._runStages(stages, names, { label });
        } else {
          const enc = dev.createCommandEncoder({ label });
          for (let i = 0; i < count; i++) for (const name of names) stages[name](enc);
          dev.queue.submit([enc.finish()]);
        }
        await dev.queue.onSubmittedWorkDone();
      };
      const result = { nFrames, count: this.count, width: cam.width, height: cam.height, accumFormat: this.drawer.accumFormat,
        sortBackend: this.sortBackend };
      this.timer.paused = true;
      for (const [name, names] of Object.entries(timed)) {
        if (only && !only.includes(name)) continue;
        await runFrames(names, 1, `warm ${name}`);
        const t0 = performance.now();
        await runFrames(names, nFrames, `time ${name}`);
        result[name] = (performance.now() - t0) / nFrames;
        // the parts of the last timed sort (in 'frame' the read-back also waits for the preprocess)
        if (name === 'sort' && this.sorter.lastCpuMs) result.sortCpu = { ...this.sorter.lastCpuMs };
      }
      this.timer.paused = false;
      if (this.timer.enabled) {
        // GPU timestamps of one more frame: per-pass ms without the wall-clock overhead
        await this._runStages(stages, ['reassemble', ...FRAME_STAGES], { label: 'timestamps', last: (e) => this.timer.resolve(e) });
        result.gpu = await this.timer.read();
      }
      result.drawn = new Uint32Array(await readBuffer(dev, this.drawArgs, 16))[1];
      out.destroy();
      return result;
    });
  }

  destroy() {
    this.reasm?.destroy();
    this.pre?.destroy();
    this.sorter?.destroy();
    this.drawer?.destroy();
    this.drawArgs?.destroy();
    this.presentTex?.destroy();
    this.timer?.destroy();
  }
}

/** How render() puts pictures on the canvas: 'webgpu' (a configured WebGPU canvas context,
 *  the normal path), or '2d' (offscreen render + read-back + putImageData: slower, but the
 *  only one that works in headless Chromium, where drawing to a WebGPU canvas texture
 *  loses the device: "A valid external Instance reference no longer exists"). 'auto'
 *  (default) picks '2d' in HeadlessChrome, else 'webgpu'. */
export function resolvePresentMode(mode = 'auto') {
  if (mode === 'webgpu' || mode === '2d') return mode;
  if (mode !== 'auto') throw new Error(`present: 'auto', 'webgpu' or '2d', not ${mode}`);
  const ua = globalThis.navigator?.userAgent ?? '';
  return /HeadlessChrome/.test(ua) ? '2d' : 'webgpu';
}

// ---- CPU helpers ----------------------------------------------------------------------
const fr = Math.fround;

/** preprocess.wgsl bounds_pass's [~x0, ~y0, x1, y1] -> [x0, y0, x1, y1]; [0, 0, 0, 0] when empty. */
function decodeBounds(b) {
  const r = [~b[0] >>> 0, ~b[1] >>> 0, b[2], b[3]];
  return r[0] < r[2] && r[1] < r[3] ? r : [0, 0, 0, 0];
}

/** gl_renderer.py's composite + quantisation, float32 order: v = C + (1 - A) bg (float32),
 *  q = clip(floor(v * 255 + 0.5), 0, 255) (float64); alpha 255. */
export function compositeQuantize(accum, background) {
  const n = accum.length / 4;
  const out = new Uint8ClampedArray(n * 4);
  const bg = [fr(background[0]), fr(background[1]), fr(background[2])];
  for (let i = 0; i < n; i++) {
    const a = fr(1 - accum[4 * i + 3]);
    for (let c = 0; c < 3; c++) {
      const v = fr(accum[4 * i + c] + fr(a * bg[c]));
      out[4 * i + c] = Math.min(255, Math.max(0, Math.floor(v * 255 + 0.5)));
    }
    out[4 * i + 3] = 255;
  }
  return out;
}

export function halfToFloat(h) {
  const out = new Float32Array(h.length);
  for (let i = 0; i < h.length; i++) {
    const v = h[i], s = v & 0x8000 ? -1 : 1, e = (v >> 10) & 0x1f, m = v & 0x3ff;
    out[i] = e === 0 ? s * m * 2 ** -24 : e === 31 ? (m ? NaN : s * Infinity) : s * (1 + m / 1024) * 2 ** (e - 15);
  }
  return out;
}

/** RGBA8 pixels -> PNG data URL (OffscreenCanvas, else a DOM canvas). */
export async function encodePNG(rgba, width, height) {
  const img = new ImageData(rgba instanceof Uint8ClampedArray ? rgba : new Uint8ClampedArray(rgba.buffer), width, height);
  let blob;
  if (typeof OffscreenCanvas !== 'undefined') {
    const c = new OffscreenCanvas(width, height);
    c.getContext('2d').putImageData(img, 0, 0);
    blob = await c.convertToBlob({ type: 'image/png' });
  } else {
    const c = document.createElement('canvas');
    c.width = width; c.height = height;
    c.getContext('2d').putImageData(img, 0, 0);
    return c.toDataURL('image/png');
  }
  return new Promise((resolve, reject) => {
    const fr2 = new FileReader();
    fr2.onload = () => resolve(fr2.result);
    fr2.onerror = () => reject(fr2.error);
    fr2.readAsDataURL(blob);
  });
}
