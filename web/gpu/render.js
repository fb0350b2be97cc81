// Splat draw (shaders/wgsl/render.wgsl): one quad (two indexed triangles) per splat,
// drawIndexedIndirect with the count written by the preprocess pass, premultiplied alpha ONE / ONE_MINUS_SRC_ALPHA far to
// near into a float target (rgba32float when float32-blendable, like the Python renderer's
// RGBA32F; else rgba16float), then a composite over the background into a canvas.
// Mirrors viewer_py/render/gl_renderer.py + shaders/glsl/splat.*.
import { GpuTimer } from './timing.js';
import { isCpuAdapter } from './constants.js';
import { createShaderModule, Uniforms } from './util.js';

export class SplatDrawer {
  /** accumFormat: override the accumulation format (benchmarks only: 'rgba16float'; the
   *  default, rgba32float where blendable, is what matches the Python renderer).
   *  rejected: how the fragment shader drops a pixel, 'discard' | 'zero' | 'auto' (default:
   *  'zero' on a CPU adapter, else 'discard'; render.wgsl DISCARD_REJECTED; the same pixels). */
  static async create(device, shaderBase, accumFormat = null, rejected = 'auto') {
    const module = await createShaderModule(device, 'render.wgsl', shaderBase);
    return new SplatDrawer(device, module, accumFormat, rejected);
  }

  constructor(device, module, accumFormat = null, rejected = 'auto') {
    this.device = device;
    this.module = module;
    this.accumFormat = accumFormat || (device.features.has('float32-blendable') ? 'rgba32float' : 'rgba16float');
    const mode = rejected ?? 'auto';
    if (!['auto', 'discard', 'zero'].includes(mode)) throw new Error(`rejected: 'auto', 'discard' or 'zero', not ${mode}`);
    this.rejected = mode === 'auto' ? (isCpuAdapter(device.adapterInfo) ? 'zero' : 'discard') : mode;
    const V = GPUShaderStage.VERTEX, F = GPUShaderStage.FRAGMENT;
    this.splatLayout = device.createBindGroupLayout({
      label: 'splat draw',
      entries: [
        { binding: 0, visibility: V | F, buffer: { type: 'uniform' } },
        { binding: 1, visibility: V, buffer: { type: 'read-only-storage' } },
        { binding: 2, visibility: V, buffer: { type: 'read-only-storage' } },
      ],
    });
    this.compLayout = device.createBindGroupLayout({
      label: 'composite',
      entries: [
        { binding: 0, visibility: V | F, buffer: { type: 'uniform' } },
        { binding: 3, visibility: F, texture: { sampleType: 'unfilterable-float' } },
        { binding: 7, visibility: V, buffer: { type: 'read-only-storage' } },
      ],
    });
    // the clear before a splat draw: zeros, blending off, over the target's dirty rectangle
    // and the new bounds (render.wgsl vs_clear)
    this.clearLayout = device.createBindGroupLayout({
      label: 'accumulation clear',
      entries: [
        { binding: 0, visibility: V, buffer: { type: 'uniform' } },
        { binding: 7, visibility: V, buffer: { type: 'read-only-storage' } },
        { binding: 8, visibility: V, buffer: { type: 'read-only-storage' } },
      ],
    });
    this.clearPipe = device.createRenderPipeline({
      label: 'accumulation clear',
      layout: device.createPipelineLayout({ bindGroupLayouts: [this.clearLayout] }),
      vertex: { module, entryPoint: 'vs_clear' },
      fragment: { module, entryPoint: 'fs_clear', targets: [{ format: this.accumFormat }] },
      primitive: { topology: 'triangle-list' },
    });
    const blend = {
      color: { srcFactor: 'one', dstFactor: 'one-minus-src-alpha', operation: 'add' },
      alpha: { srcFactor: 'one', dstFactor: 'one-minus-src-alpha', operation: 'add' },
    };
    this.splatPipe = device.createRenderPipeline({
      label: 'splats',
      layout: device.createPipelineLayout({ bindGroupLayouts: [this.splatLayout] }),
      vertex: { module, entryPoint: 'vs_splat' },
      // a rejected pixel: discarded, or a zero that the blend leaves as it was (render.wgsl header)
      fragment: { module, entryPoint: 'fs_splat', targets: [{ format: this.accumFormat, blend }],
        constants: { DISCARD_REJECTED: this.rejected === 'discard' ? 1 : 0 } },
      primitive: { topology: 'triangle-list', cullMode: 'none' },
    });
    // [6 x visible, 1, 0, 0] from the preprocess pass's instance count (render.wgsl expand_args)
    this.argsLayout = device.createBindGroupLayout({
      label: 'expand draw args',
      entries: [
        { binding: 4, visibility: GPUShaderStage.COMPUTE, buffer: { type: 'read-only-storage' } },
        { binding: 5, visibility: GPUShaderStage.COMPUTE, buffer: { type: 'storage' } },
      ],
    });
    this.argsPipe = device.createComputePipeline({
      label: 'expand draw args',
      layout: device.createPipelineLayout({ bindGroupLayouts: [this.argsLayout] }),
      compute: { module, entryPoint: 'expand_args' },
    });
    this.flatArgs = device.createBuffer({ label: 'splat draw args', size: 20,
      usage: GPUBufferUsage.STORAGE | GPUBufferUsage.INDIRECT | GPUBufferUsage.COPY_DST });
    this.indexCapacity = 0;
    this.indices = null;
    this.argsGroups = new WeakMap();
    this.compPipes = new Map();
    this.uniforms = new Map(); // per target size
    this.targets = new Map();
  }

  /** Uniforms (size, viewport origin, background), one buffer per size and origin: a
   *  queue.writeBuffer lands before the submission, so buffers shared by two passes of one
   *  submission would both see the last values. */
  _uniform(width, height, background, x = 0, y = 0) {
    const key = `${width}x${height}@${x},${y}`;
    let u = this.uniforms.get(key);
    if (!u) {
      u = new Uniforms(this.device, `draw uniforms ${key}`, [['size', 'vec2f'], ['origin', 'vec2f'], ['background', 'vec4f']]);
      this.uniforms.set(key, u);
    }
    const bg = background ?? [0, 0, 0];
    return u.write({ size: [width, height], origin: [x, y], background: [bg[0], bg[1], bg[2], 1] });
  }

  /** Index buffer for `splats` quads: splat i = vertices 4i..4i+3, triangles (0, 1, 2) (2, 1, 3). */
  ensureIndices(splats) {
    if (splats <= this.indexCapacity) return;
    this.indices?.destroy();
    const idx = new Uint32Array(6 * splats);
    for (let i = 0, v = 0; i < idx.length; i += 6, v += 4) {
      idx[i] = v; idx[i + 1] = v + 1; idx[i + 2] = v + 2; idx[i + 3] = v + 2; idx[i + 4] = v + 1; idx[i + 5] = v + 3;
    }
    this.indices = this.device.createBuffer({ label: 'splat quad indices', size: idx.byteLength, usage: GPUBufferUsage.INDEX | GPUBufferUsage.COPY_DST });
    this.device.queue.writeBuffer(this.indices, 0, idx);
    this.indexCapacity = splats;
  }

  /** The float accumulation texture for a size (cached; 'screen' and 'capture' slots), with
   *  its dirty rectangle (a buffer of [~x0, ~y0, x1, y1], as Preprocessor.bounds: where the
   *  last draw into it wrote; zeros: nothing, a new texture being all zero). */
  target(width, height, slot = 'screen') {
    let t = this.targets.get(slot);
    if (!t || t.width !== width || t.height !== height) {
      t?.texture.destroy();
      t?.dirty.destroy();
      const texture = this.device.createTexture({
        label: `accum ${slot}`, size: [width, height], format: this.accumFormat,
        usage: GPUTextureUsage.RENDER_ATTACHMENT | GPUTextureUsage.COPY_SRC | GPUTextureUsage.TEXTURE_BINDING,
      });
      const dirty = this.device.createBuffer({ label: `accum ${slot} dirty rectangle`, size: 16,
        usage: GPUBufferUsage.STORAGE | GPUBufferUsage.COPY_DST });
      t = { texture, view: texture.createView(), width, height, dirty, bgs: new Map(), clearGroups: new Map() };
      this.targets.set(slot, t);
    }
    return t;
  }

  /** Record the splat draw into target `t`, which it first clears to zero. `bufs`: {order,
   *  splats, drawArgs, bounds}; bounds (Preprocessor.bounds, the drawn quads' rectangle):
   *  only it and the target's dirty rectangle are cleared (elsewhere the target is still
   *  zero), and it becomes the dirty rectangle. timestampWrites: timing.js
   *  GpuTimer.passWrites (optional). */
  encodeSplats(encoder, t, bufs, background, timestampWrites) {
    if (!bufs.bounds) throw new Error('encodeSplats: bufs.bounds (Preprocessor.bounds) is required');
    const [tsFirst, tsLast] = bufs.drawArgs ? GpuTimer.split(timestampWrites) : [undefined, timestampWrites];
    const u = this._uniform(t.width, t.height, background);
    const key = bufs.generation;
    let bg = t.bgs.get(key);
    if (!bg) {
      bg = this.device.createBindGroup({
        layout: this.splatLayout,
        entries: [{ binding: 0, resource: { buffer: u } }, { binding: 1, resource: { buffer: bufs.order } },
          { binding: 2, resource: { buffer: bufs.splats } }],
      });
      t.bgs.clear();
      t.bgs.set(key, bg);
    }
    if (bufs.drawArgs) {
      let ag = this.argsGroups.get(bufs.drawArgs);
      if (!ag) {
        ag = this.device.createBindGroup({
          layout: this.argsLayout,
          entries: [{ binding: 4, resource: { buffer: bufs.drawArgs, size: 16 } }, { binding: 5, resource: { buffer: this.flatArgs } }],
        });
        this.argsGroups.set(bufs.drawArgs, ag);
      }
      const cp = encoder.beginComputePass({ label: 'expand draw args', timestampWrites: tsFirst });
      cp.setPipeline(this.argsPipe);
      cp.setBindGroup(0, ag);
      cp.dispatchWorkgroups(1);
      cp.end();
    }
    const pass = encoder.beginRenderPass({
      label: 'splats', timestampWrites: tsLast,
      colorAttachments: [{ view: t.view, loadOp: 'load', storeOp: 'store' }],
    });
    let cg = t.clearGroups.get(bufs.bounds);
    if (!cg) {
      cg = this.device.createBindGroup({
        layout: this.clearLayout,
        entries: [{ binding: 0, resource: { buffer: u } }, { binding: 7, resource: { buffer: bufs.bounds } },
          { binding: 8, resource: { buffer: t.dirty } }],
      });
      t.clearGroups.set(bufs.bounds, cg);
    }
    pass.setPipeline(this.clearPipe);
    pass.setBindGroup(0, cg);
    pass.draw(6);
    if (bufs.drawArgs) {
      pass.setPipeline(this.splatPipe);
      pass.setBindGroup(0, bg);
      pass.setIndexBuffer(this.indices, 'uint32');
      pass.drawIndexedIndirect(this.flatArgs, 0);
    }
    pass.end();
    encoder.copyBufferToBuffer(bufs.bounds, 0, t.dirty, 0, 16); // what this draw wrote: the next one clears it
  }

  /** Record the composite of target `t` over the background into `outView` (format).
   *  opts {x, y, load, outWidth, outHeight, bounds}: draw into the viewport at (x, y) of an
   *  output of outWidth x outHeight (stereo: two half-width views), keeping what is there
   *  (load: true) instead of clearing it to the background; bounds (required): a buffer of
   *  [~x0, ~y0, x1, y1] target pixels outside which `t` is zero (Preprocessor.bounds: the
   *  drawn quads'): only that rectangle is composited, the rest stays the cleared background. */
  encodeComposite(encoder, t, outView, format, background, opts) {
    if (!opts?.bounds) throw new Error('encodeComposite: opts.bounds (Preprocessor.bounds) is required');
    const x = opts.x ?? 0, y = opts.y ?? 0;
    let pipe = this.compPipes.get(format);
    if (!pipe) {
      pipe = this.device.createRenderPipeline({
        label: `composite ${format}`,
        layout: this.device.createPipelineLayout({ bindGroupLayouts: [this.compLayout] }),
        vertex: { module: this.module, entryPoint: 'vs_composite' },
        fragment: { module: this.module, entryPoint: 'fs_composite', targets: [{ format }] },
        primitive: { topology: 'triangle-list' },
      });
      this.compPipes.set(format, pipe);
    }
    const u = this._uniform(t.width, t.height, background, x, y);
    const group = this.device.createBindGroup({
      layout: this.compLayout,
      entries: [{ binding: 0, resource: { buffer: u } }, { binding: 3, resource: t.view },
        { binding: 7, resource: { buffer: opts.bounds } }],
    });
    const bg = background ?? [0, 0, 0];
    const pass = encoder.beginRenderPass({
      label: 'composite',
      colorAttachments: [{ view: outView, clearValue: [bg[0], bg[1], bg[2], 1], loadOp: opts.load ? 'load' : 'clear', storeOp: 'store' }],
    });
    if (x || y || opts.outWidth) {
      const ow = opts.outWidth ?? t.width + x, oh = opts.outHeight ?? t.height + y;
      pass.setViewport(x, y, Math.min(t.width, ow - x), Math.min(t.height, oh - y), 0, 1);
      pass.setScissorRect(x, y, Math.min(t.width, ow - x), Math.min(t.height, oh - y));
    }
    pass.setPipeline(pipe);
    pass.setBindGroup(0, group);
    pass.draw(6);
    pass.end();
  }

  destroy() {
    this.flatArgs?.destroy();
    this.indices?.destroy();
    for (const t of this.targets.values()) { t.texture.destroy(); t.dirty.destroy(); }
    for (const u of this.uniforms.values()) u.destroy();
  }
}
