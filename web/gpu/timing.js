// Per-pass GPU times from `timestamp-query` where the device has it (device.js requests the
// feature when the adapter offers it; SwiftShader does not): each stage's passes get
// timestampWrites (the first pass's beginning, the last pass's end), resolved into a buffer
// and read back asynchronously. Without the feature every method is a no-op and callers
// keep the wall-clock method (queue.onSubmittedWorkDone around separate submissions).
//
//   const ts = timer.passWrites('sort');    // undefined, or {querySet, beginning..., end...}
//   encoder.beginComputePass({timestampWrites: ts});  ...
//   timer.resolve(encoder); queue.submit(...); timer.collect(stats)  // stats.gpuPassMs = {sort: ms, ...}

const MAX_QUERIES = 64;

export class GpuTimer {
  constructor(device) {
    this.device = device;
    this.enabled = device.features.has('timestamp-query');
    this.used = [];       // [name, begin index] of the passes recorded since the last resolve
    this.busy = false;    // a read-back is in flight: record no timestamps meanwhile
    this.paused = false;  // set while timing by wall clock (timeStages): no timestamps
    this.last = null;     // {name: ms} of the last read-back
    if (!this.enabled) return;
    this.querySet = device.createQuerySet({ type: 'timestamp', count: MAX_QUERIES });
    this.resolveBuf = device.createBuffer({ size: MAX_QUERIES * 8, usage: GPUBufferUsage.QUERY_RESOLVE | GPUBufferUsage.COPY_SRC });
    this.staging = device.createBuffer({ size: MAX_QUERIES * 8, usage: GPUBufferUsage.COPY_DST | GPUBufferUsage.MAP_READ });
  }

  /** timestampWrites for the passes of stage `name` (beginning on the first pass, end on the
   *  last: see split()), or undefined (no feature, read-back busy, paused, or the set is full).
   *  Whoever records them resolves them (resolve + collect/read) in the same frame. */
  passWrites(name) {
    if (!this.enabled || this.busy || this.paused || 2 * (this.used.length + 1) > MAX_QUERIES) return undefined;
    const begin = 2 * this.used.length;
    this.used.push([name, begin]);
    return { querySet: this.querySet, beginningOfPassWriteIndex: begin, endOfPassWriteIndex: begin + 1 };
  }

  /** A stage of several passes: [the first pass's writes, the last pass's]. */
  static split(ts) {
    if (!ts) return [undefined, undefined];
    return [{ querySet: ts.querySet, beginningOfPassWriteIndex: ts.beginningOfPassWriteIndex },
      { querySet: ts.querySet, endOfPassWriteIndex: ts.endOfPassWriteIndex }];
  }

  /** Record the resolve of the timestamps written so far into `encoder` (before submit). */
  resolve(encoder) {
    if (!this.enabled || this.busy || !this.used.length) return;
    const n = 2 * this.used.length;
    encoder.resolveQuerySet(this.querySet, 0, n, this.resolveBuf, 0);
    encoder.copyBufferToBuffer(this.resolveBuf, 0, this.staging, 0, n * 8);
    this.pendingNames = this.used;
    this.used = [];
    this.busy = true;
  }

  /** After the submit: resolves to {name: ms} (the sum of that name's passes), or null. */
  read() {
    if (!this.busy) return Promise.resolve(null);
    const names = this.pendingNames;
    return this.staging.mapAsync(GPUMapMode.READ).then(() => {
      const t = new BigUint64Array(this.staging.getMappedRange(), 0, 2 * names.length);
      const out = {};
      names.forEach(([name, i]) => {
        const ms = Number(t[i + 1] - t[i]) / 1e6;
        out[name] = (out[name] ?? 0) + (ms >= 0 ? ms : 0); // a reset counter gives nonsense: 0
      });
      this.staging.unmap();
      this.busy = false;
      this.last = out;
      return out;
    }, () => { this.busy = false; return null; });
  }

  /** read(), merged into stats.gpuPassMs (the overlay's and the benchmark's numbers). */
  collect(stats) {
    this.read().then((ms) => { if (ms) stats.gpuPassMs = { ...(stats.gpuPassMs ?? {}), ...ms }; });
  }

  destroy() {
    this.querySet?.destroy();
    this.resolveBuf?.destroy();
    this.staging?.destroy();
  }
}
