// Multi-level exclusive scan of a u32 storage buffer (shaders/wgsl/scan.wgsl).
import { blockConstants } from './constants.js';
import { bindGroup, createBuffer, createShaderModule, dispatch, layout, STORAGE, Uniforms } from './util.js';

export class Scanner {
  /** Scans `data` (a GPUBuffer of >= capacity u32) in place. Level buffers are sized for
   *  `capacity`; encode() takes the actual element count each time. `perThread`: elements
   *  per thread (default by the adapter, constants.js blockConstants). */
  static async create(device, data, capacity, shaderBase, perThread) {
    return new Scanner(device, await Scanner.loadModule(device, shaderBase, perThread), data, capacity);
  }

  /** {module, perWorkgroup}: scan.wgsl with the device's block size (SCAN_PER_WG). */
  static async loadModule(device, shaderBase, perThread) {
    const consts = blockConstants(device, { SCAN_PER_THREAD: perThread });
    return { module: await createShaderModule(device, 'scan.wgsl', shaderBase, consts), perWorkgroup: consts.SCAN_PER_WG };
  }

  constructor(device, { module, perWorkgroup }, data, capacity) {
    this.device = device;
    this.capacity = capacity;
    this.perWorkgroup = perWorkgroup;
    const per = perWorkgroup;
    this.layout = layout(device, 'wwu', GPUShaderStage.COMPUTE, 'scan');
    const pl = device.createPipelineLayout({ bindGroupLayouts: [this.layout] });
    this.scanPipe = device.createComputePipeline({ layout: pl, compute: { module, entryPoint: 'scan_blocks' } });
    this.addPipe = device.createComputePipeline({ layout: pl, compute: { module, entryPoint: 'add_offsets' } });
    this.levels = [];
    let buf = data;
    let n = Math.max(1, capacity);
    for (;;) {
      const blocks = Math.ceil(n / per);
      const sums = createBuffer(device, blocks * 4, STORAGE(), 'scan sums');
      const params = new Uniforms(device, 'scan params', [['n', 'u32']]);
      this.levels.push({ data: buf, sums, params, bg: bindGroup(device, this.layout, [buf, sums, params.buffer]) });
      if (blocks === 1) break;
      buf = sums;
      n = blocks;
    }
  }

  /** Record the scan of the first `n` elements (n <= capacity) into compute pass `pass`.
   *  Writes the level sizes with queue.writeBuffer (so all scans of this Scanner in one
   *  submission must use the same n). */
  encode(pass, n) {
    if (n > this.capacity) throw new Error(`scan of ${n} > capacity ${this.capacity}`);
    const per = this.perWorkgroup;
    const sizes = [];
    let m = Math.max(1, n);
    for (let k = 0; k < this.levels.length; k++) {
      sizes.push(m);
      this.levels[k].params.write({ n: m });
      if (m <= per) break;
      m = Math.ceil(m / per);
    }
    for (let k = 0; k < sizes.length; k++) {
      pass.setPipeline(this.scanPipe);
      pass.setBindGroup(0, this.levels[k].bg);
      dispatch(pass, this.device, Math.ceil(sizes[k] / per));
    }
    for (let k = sizes.length - 2; k >= 0; k--) {
      pass.setPipeline(this.addPipe);
      pass.setBindGroup(0, this.levels[k].bg);
      dispatch(pass, this.device, Math.ceil(sizes[k] / per));
    }
  }

  destroy() {
    for (const l of this.levels) { l.sums.destroy(); l.params.destroy(); }
  }
}
