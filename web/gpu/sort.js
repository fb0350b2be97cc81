// GPU radix sort of (u32 key, u32 value) pairs, stable, ascending (shaders/wgsl/sort.wgsl):
// 8 passes of 4 bits, each histogram -> scan (scan.js) -> scatter. Portable: no subgroups,
// no inter-workgroup spinning.
import { Scanner } from './scan.js';
import { bindGroup, createBuffer, createShaderModule, dispatch, layout, STORAGE, UNIFORM } from './util.js';

const PER_WG = 2048;
const BITS = 4;
const PASSES = 32 / BITS;

export class RadixSort {
  /** Sorts keys/values of up to `capacity` pairs. `keys`/`values` (GPUBuffers, >= capacity
   *  u32) hold the input and, after encode(), the sorted output; two scratch buffers are
   *  allocated here. */
  static async create(device, capacity, { keys, values, shaderBase } = {}) {
    return new RadixSort(device, await RadixSort.loadModules(device, shaderBase), capacity, keys, values);
  }

  /** {sort, scan} shader modules, to construct sorters synchronously (e.g. on regrowth). */
  static async loadModules(device, shaderBase) {
    const [sort, scan] = await Promise.all([createShaderModule(device, 'sort.wgsl', shaderBase),
      createShaderModule(device, 'scan.wgsl', shaderBase)]);
    return { sort, scan };
  }

  constructor(device, modules, capacity, keys, values) {
    const module = modules.sort;
    this.device = device;
    this.capacity = Math.max(1, capacity);
    this.maxBlocks = Math.ceil(this.capacity / PER_WG);
    const bytes = this.capacity * 4;
    this.keys = keys ?? createBuffer(device, bytes, STORAGE(), 'sort keys');
    this.values = values ?? createBuffer(device, bytes, STORAGE(), 'sort values');
    this.ownsIO = !keys;
    this.keys2 = createBuffer(device, bytes, STORAGE(), 'sort keys scratch');
    this.values2 = createBuffer(device, bytes, STORAGE(), 'sort values scratch');
    this.hist = createBuffer(device, 16 * this.maxBlocks * 4, STORAGE(), 'sort histogram');
    this.layout = layout(device, 'urrwww', GPUShaderStage.COMPUTE, 'sort');
    const pl = device.createPipelineLayout({ bindGroupLayouts: [this.layout] });
    this.histPipe = device.createComputePipeline({ layout: pl, compute: { module, entryPoint: 'histogram' } });
    this.scatterPipe = device.createComputePipeline({ layout: pl, compute: { module, entryPoint: 'scatter' } });
    this.passes = [];
    for (let p = 0; p < PASSES; p++) {
      const params = createBuffer(device, 16, UNIFORM(), `sort pass ${p}`);
      const src = p % 2 === 0 ? [this.keys, this.values] : [this.keys2, this.values2];
      const dst = p % 2 === 0 ? [this.keys2, this.values2] : [this.keys, this.values];
      this.passes.push({ params, bg: bindGroup(device, this.layout, [params, ...src, ...dst, this.hist]) });
    }
    this.scanner = new Scanner(device, modules.scan, this.hist, 16 * this.maxBlocks);
  }

  /** Record the sort of the first n pairs (in this.keys / this.values, sorted in place). */
  encode(encoder, n) {
    if (n > this.capacity) throw new Error(`sort of ${n} > capacity ${this.capacity}`);
    if (n <= 1) return;
    const blocks = Math.ceil(n / PER_WG);
    const pass = encoder.beginComputePass({ label: 'radix sort' });
    for (let p = 0; p < PASSES; p++) {
      this.device.queue.writeBuffer(this.passes[p].params, 0, new Uint32Array([n, p * BITS, blocks, 0]));
      pass.setPipeline(this.histPipe);
      pass.setBindGroup(0, this.passes[p].bg);
      dispatch(pass, this.device, blocks);
      this.scanner.encode(pass, 16 * blocks);
      pass.setPipeline(this.scatterPipe);
      pass.setBindGroup(0, this.passes[p].bg);
      dispatch(pass, this.device, blocks);
    }
    pass.end();
  }

  destroy() {
    const own = this.ownsIO ? [this.keys, this.values] : [];
    for (const b of [...own, this.keys2, this.values2, this.hist, ...this.passes.map((p) => p.params)]) b.destroy();
    this.scanner.destroy();
  }
}
