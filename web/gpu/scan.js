// Multi-level exclusive scan of a u32 storage buffer (shaders/wgsl/scan.wgsl).
import { bindGroup, createBuffer, createShaderModule, dispatch, layout, STORAGE, UNIFORM } from './util.js';

export const SCAN_BLOCK = 1024;

export class Scanner {
  /** Scans `data` (a GPUBuffer of >= capacity u32) in place. Level buffers are sized for
   *  `capacity`; encode() takes the actual element count each time. */
  static async create(device, data, capacity, shaderBase) {
    const module = await createShaderModule(device, 'scan.wgsl', shaderBase);
    return new Scanner(device, module, data, capacity);
  }

  constructor(device, module, data, capacity) {
    this.device = device;
    this.capacity = capacity;
    this.layout = layout(device, 'wwu', GPUShaderStage.COMPUTE, 'scan');
    const pl = device.createPipelineLayout({ bindGroupLayouts: [this.layout] });
    this.scanPipe = device.createComputePipeline({ layout: pl, compute: { module, entryPoint: 'scan_blocks' } });
    this.addPipe = device.createComputePipeline({ layout: pl, compute: { module, entryPoint: 'add_offsets' } });
    this.levels = [];
    let buf = data;
    let n = Math.max(1, capacity);
    for (;;) {
      const blocks = Math.ceil(n / SCAN_BLOCK);
      const sums = createBuffer(device, blocks * 4, STORAGE(), 'scan sums');
      const params = createBuffer(device, 16, UNIFORM(), 'scan params');
      this.levels.push({ data: buf, sums, params, bg: bindGroup(device, this.layout, [buf, sums, params]) });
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
    const sizes = [];
    let m = Math.max(1, n);
    for (let k = 0; k < this.levels.length; k++) {
      sizes.push(m);
      this.device.queue.writeBuffer(this.levels[k].params, 0, new Uint32Array([m, 0, 0, 0]));
      if (m <= SCAN_BLOCK) break;
      m = Math.ceil(m / SCAN_BLOCK);
    }
    for (let k = 0; k < sizes.length; k++) {
      pass.setPipeline(this.scanPipe);
      pass.setBindGroup(0, this.levels[k].bg);
      dispatch(pass, this.device, Math.ceil(sizes[k] / SCAN_BLOCK));
    }
    for (let k = sizes.length - 2; k >= 0; k--) {
      pass.setPipeline(this.addPipe);
      pass.setBindGroup(0, this.levels[k].bg);
      dispatch(pass, this.device, Math.ceil(sizes[k] / SCAN_BLOCK));
    }
  }

  destroy() {
    for (const l of this.levels) { l.sums.destroy(); l.params.destroy(); }
  }
}
