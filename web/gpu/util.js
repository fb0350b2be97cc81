// Small WebGPU helpers shared by the passes (web/gpu/*.js).
import { wgslConstants } from './constants.js';

const shaderCache = new Map();

/** Where the WGSL files live: ../../shaders/wgsl/ next to this module (the repository
 *  layout; a server must serve /shaders/wgsl/ beside /web/), unless overridden. */
export const DEFAULT_SHADER_BASE = new URL('../../shaders/wgsl/', import.meta.url).href;

/** Fetch a WGSL file (cached per URL), includes resolved; its `//!constants` line is
 *  substituted by createShaderModule. */
export async function loadShaderSource(name, base = DEFAULT_SHADER_BASE) {
  const url = new URL(name, base).href;
  if (!shaderCache.has(url)) {
    shaderCache.set(url, fetch(url).then((r) => {
      if (!r.ok) throw new Error(`cannot load shader ${url}: HTTP ${r.status}`);
      return r.text();
    }).then((code) => resolveIncludes(code, base)));
  }
  return shaderCache.get(url);
}

/** Shader chunks (PlayCanvas style): a line `//!include chunks/NAME.wgsl` is replaced by
 *  that file, so logic two passes share (the workgroup scan) is written once; the line
 *  `//!constants` (createShaderModule) by the constants of constants.js (block sizes JS
 *  relies on too). */
async function resolveIncludes(code, base) {
  const re = /^\/\/!include (\S+)\s*$/m;
  for (let guard = 0; re.test(code); guard++) {
    if (guard > 16) throw new Error('shader includes nest too deeply');
    const chunk = await loadShaderSource(code.match(re)[1], base);
    code = code.replace(re, () => chunk);
  }
  return code;
}

/** Create a shader module and fail loudly on WGSL compile errors. `constants`: entries of
 *  constants.js WGSL_CONSTANTS replaced in this module (sortConstants). */
export async function createShaderModule(device, name, base, constants = {}) {
  const code = (await loadShaderSource(name, base)).replace(/^\/\/!constants\s*$/m, () => wgslConstants(constants));
  const module = device.createShaderModule({ label: name, code });
  if (module.getCompilationInfo) {
    const info = await module.getCompilationInfo();
    const errors = info.messages.filter((m) => m.type === 'error');
    if (errors.length) {
      throw new Error(`${name}: ` + errors.map((m) => `${m.lineNum}:${m.linePos} ${m.message}`).join('\n'));
    }
  }
  return module;
}

export const roundUp = (n, a) => Math.ceil(n / a) * a;

// WGSL host-shareable layout of the uniform field types: [size, alignment, float?]
const FIELD = {
  f32: [4, 4, true], u32: [4, 4, false], vec2f: [8, 8, true], vec2u: [8, 8, false],
  vec3f: [12, 16, true], vec4f: [16, 16, true], vec4u: [16, 16, false],
};

/** A uniform buffer written by field name, with WGSL's layout rules, instead of hand
 *  offsets: `new Uniforms(device, 'label', [['view0', 'vec4f'], ['n', 'u32'], ...])` must list
 *  the WGSL struct's members in order; write({view0: [..], n: 5}) writes all fields (missing
 *  ones as 0) with one queue.writeBuffer. */
export class Uniforms {
  constructor(device, label, fields) {
    this.device = device;
    let off = 0;
    this.fields = fields.map(([name, type]) => {
      const t = FIELD[type];
      if (!t) throw new Error(`Uniforms ${label}: unknown type ${type}`);
      off = roundUp(off, t[1]);
      const f = { name, offset: off / 4, length: t[0] / 4, float: t[2] };
      off += t[0];
      return f;
    });
    this.size = Math.max(16, roundUp(off, 16));
    this.data = new ArrayBuffer(this.size);
    this.f32 = new Float32Array(this.data);
    this.u32 = new Uint32Array(this.data);
    this.buffer = device.createBuffer({ label, size: this.size, usage: UNIFORM() });
  }

  write(values) {
    this.u32.fill(0);
    for (const f of this.fields) {
      const v = values[f.name];
      if (v === undefined) continue;
      const view = f.float ? this.f32 : this.u32;
      if (f.length === 1) view[f.offset] = v;
      else view.set(Array.from(v).slice(0, f.length), f.offset);
    }
    this.device.queue.writeBuffer(this.buffer, 0, this.data);
    return this.buffer;
  }

  destroy() { this.buffer.destroy(); }
}

/** A buffer of at least `size` bytes (rounded up to 16, min 16). */
export function createBuffer(device, size, usage, label) {
  return device.createBuffer({ label, size: Math.max(16, roundUp(size, 16)), usage });
}

export const STORAGE = () => GPUBufferUsage.STORAGE | GPUBufferUsage.COPY_DST | GPUBufferUsage.COPY_SRC;
export const UNIFORM = () => GPUBufferUsage.UNIFORM | GPUBufferUsage.COPY_DST;

/** queue.writeBuffer for any byte length (writeBuffer needs multiples of 4: the tail is
 *  padded with zeros). `data` is a TypedArray or ArrayBuffer. */
export function writeBytes(device, buffer, offset, data) {
  const u8 = data instanceof Uint8Array ? data
    : ArrayBuffer.isView(data) ? new Uint8Array(data.buffer, data.byteOffset, data.byteLength)
      : new Uint8Array(data);
  const body = u8.byteLength & ~3;
  if (body) device.queue.writeBuffer(buffer, offset, u8.buffer, u8.byteOffset, body);
  const tail = u8.byteLength - body;
  if (tail) {
    const pad = new Uint8Array(4);
    pad.set(u8.subarray(body));
    device.queue.writeBuffer(buffer, offset + body, pad);
  }
}

/** Workgroup grid for `groups` workgroups within maxComputeWorkgroupsPerDimension:
 *  [x, y]; shaders linearise with wid.x + wid.y * num_workgroups.x and guard the excess. */
export function grid(device, groups) {
  const max = device.limits.maxComputeWorkgroupsPerDimension;
  if (groups <= max) return [Math.max(1, groups), 1];
  const y = Math.ceil(groups / max);
  return [Math.ceil(groups / y), y];
}

export function dispatch(pass, device, groups) {
  const [x, y] = grid(device, groups);
  pass.dispatchWorkgroups(x, y);
}

/** Bind group layout entries: kinds 'u' uniform, 'r' read-only storage, 'w' storage. */
export function layout(device, kinds, visibility = GPUShaderStage.COMPUTE, label) {
  return device.createBindGroupLayout({
    label,
    entries: [...kinds].map((k, i) => ({
      binding: i, visibility,
      buffer: { type: k === 'u' ? 'uniform' : k === 'r' ? 'read-only-storage' : 'storage' },
    })),
  });
}

export function bindGroup(device, lay, buffers, label) {
  return device.createBindGroup({
    label, layout: lay,
    entries: buffers.map((b, i) => ({ binding: i, resource: b.buffer ? b : { buffer: b } })),
  });
}

/** Copy `size` bytes of `src` (from `offset`) to a fresh staging buffer and map it:
 *  resolves to an ArrayBuffer copy. */
export async function readBuffer(device, src, size, offset = 0) {
  const n = Math.max(4, roundUp(size, 4));
  const staging = device.createBuffer({ size: n, usage: GPUBufferUsage.COPY_DST | GPUBufferUsage.MAP_READ });
  const enc = device.createCommandEncoder();
  enc.copyBufferToBuffer(src, offset, staging, 0, n);
  device.queue.submit([enc.finish()]);
  await staging.mapAsync(GPUMapMode.READ);
  const out = staging.getMappedRange().slice(0, size);
  staging.unmap();
  staging.destroy();
  return out;
}
