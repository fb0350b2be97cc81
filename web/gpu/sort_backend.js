// The draw-order sort behind one interface, as PlayCanvas picks a CPU (worker) or a GPU
// sorter for its splats (web/gpu/README.md "Sort backends"):
//   'gpu': sort.js RadixSort, recorded into the frame's command encoder (4 passes x 4 bits);
//   'cpu': sort_cpu.js CpuSort, the keys read back, a JS counting sort, the order uploaded;
//          the frame waits for it between the preprocess and the draw (pipeline.js _runStages).
// 'auto' (default): 'cpu' on a CPU adapter (constants.js isCpuAdapter: SwiftShader), where the
// compute shaders are emulated on the same cores and the radix sort costs 5-10x the JS sort;
// 'gpu' elsewhere. Both give the same order (docs/VIEWER.md "Draw order").
import { isCpuAdapter } from './constants.js';
import { RadixSort } from './sort.js';
import { CpuSort } from './sort_cpu.js';
import { createBuffer, STORAGE } from './util.js';

export const SORT_BACKENDS = Object.freeze(['auto', 'gpu', 'cpu']);

/** 'gpu' | 'cpu' for `device` and the pipeline option sortBackend ('auto' | 'gpu' | 'cpu'). */
export function resolveSortBackend(device, mode = 'auto') {
  if (!SORT_BACKENDS.includes(mode)) throw new Error(`sortBackend: 'auto', 'gpu' or 'cpu', not ${JSON.stringify(mode)}`);
  if (mode !== 'auto') return mode;
  return isCpuAdapter(device?.adapterInfo) ? 'cpu' : 'gpu';
}

export class DrawSorter {
  /** keys / values (owned here): the preprocess's output and the draw's order; depthRange:
   *  the preprocess's range buffer; modules: RadixSort.loadModules (the GPU sort is built
   *  even with the CPU backend, lazily, for synchronous recorders: encodeGpu). */
  constructor(device, modules, capacity, { depthRange, backend }) {
    this.device = device;
    this.modules = modules;
    this.capacity = Math.max(1, capacity);
    this.depthRange = depthRange;
    this.backend = backend;
    this.keys = createBuffer(device, 4 * this.capacity, STORAGE(), 'sort keys');
    this.values = createBuffer(device, 4 * this.capacity, STORAGE(), 'sort values (draw order)');
    this.cpu = backend === 'cpu' ? new CpuSort(device, this.capacity, { keys: this.keys, values: this.values, depthRange }) : null;
    this.gpu = null;
  }

  /** Whether the frame must wait for finish() before recording the draw. */
  get async() { return this.cpu !== null; }

  /** Record the sort of the first n keys: the whole GPU sort, or the CPU backend's read-back
   *  (then finish() after the submission). */
  encode(encoder, n, timestampWrites) {
    if (this.cpu) this.cpu.encode(encoder, n);
    else this.encodeGpu(encoder, n, timestampWrites);
  }

  /** After encode()'s submission: the CPU sort and its upload (a promise of the drawn count);
   *  null for the GPU backend (nothing to wait for). */
  finish() {
    return this.cpu ? this.cpu.finish() : null;
  }

  /** The GPU radix sort whatever the backend: for recorders that cannot wait (encodeView). */
  encodeGpu(encoder, n, timestampWrites) {
    this.gpu ??= new RadixSort(this.device, this.modules, this.capacity,
      { keys: this.keys, values: this.values, depthRange: this.depthRange });
    this.gpu.encode(encoder, n, timestampWrites);
  }

  /** Wall ms of the CPU backend's last sort {readback, sort, upload, total, drawn}, or null. */
  get lastCpuMs() { return this.cpu?.last ?? null; }

  destroy() {
    this.cpu?.destroy();
    this.gpu?.destroy();
    this.keys.destroy();
    this.values.destroy();
  }
}
