// Constants shared by the JS passes and the WGSL shaders, written once here. WGSL sources
// get them through the line `//!constants` (util.js substitutes `const NAME: u32 = Vu;` for
// every entry of WGSL_CONSTANTS), so a block size changed here changes both sides.

export const WGSL_CONSTANTS = Object.freeze({
  WG: 256,              // threads per workgroup, every compute pass
  SCAN_PER_THREAD: 4,   // scan.wgsl: elements per thread
  SCAN_PER_WG: 1024,    //   = WG * SCAN_PER_THREAD
  SORT_PER_THREAD: 8,   // sort.wgsl: keys per thread on a GPU (sortConstants: CPU adapters)
  SORT_PER_WG: 2048,    //   = WG * SORT_PER_THREAD (<= 65535: 16-bit packed digit counters)
  SORT_DIGIT_BITS: 4,   // bits per radix pass
  DEPTH_KEY_BITS: 16,   // the draw-order key (docs/VIEWER.md "Draw order"): 16-bit quantized depth
  DEPTH_KEY_MAX: 65534, // largest key of a drawn splat; 65535 = not drawn (sorted last)
  REASM_PER_THREAD: 16, // reassemble.wgsl: consecutive pixels per thread (half a mask word)
  SPLAT_VEC4: 4,        // vec4<f32> per projected splat (preprocess.wgsl layout)
  GAUSS_VEC4: 4,        // vec4<f32> per float Gaussian (reassemble.wgsl layout)
  CODE_WORDS: 6,        // u32 per Gaussian in the codes buffer
});

export const {
  WG, SCAN_PER_WG, SORT_PER_WG, SORT_DIGIT_BITS, DEPTH_KEY_BITS, DEPTH_KEY_MAX, REASM_PER_THREAD, SPLAT_VEC4, GAUSS_VEC4,
  CODE_WORDS,
} = WGSL_CONSTANTS;

// Keys per thread of the sort on a CPU adapter (SwiftShader): it runs a workgroup's threads
// as coroutines on a few cores and pays per workgroup and per barrier, so few large blocks
// sort fastest (99K keys: 8 per thread 169 ms, 16: 111, 32: 69, 64: 51, 128: 48; 643K:
// 8: 1,074 ms, 64: 284; same order). A GPU wants many workgroups and few registers: 8.
export const SORT_PER_THREAD_CPU = 64;

/** Whether an adapter info (GPUDevice.adapterInfo) is a CPU implementation of WebGPU. */
export function isCpuAdapter(info) {
  return !!info && (info.isFallbackAdapter === true || /swiftshader/i.test(`${info.architecture} ${info.vendor} ${info.description}`));
}

/** The sort's block constants for `keysPerThread` keys a thread (default: by the device's
 *  adapter, SORT_PER_THREAD or SORT_PER_THREAD_CPU), as WGSL_CONSTANTS overrides. */
export function sortConstants(device, keysPerThread) {
  const kpt = keysPerThread ?? (isCpuAdapter(device?.adapterInfo) ? SORT_PER_THREAD_CPU : WGSL_CONSTANTS.SORT_PER_THREAD);
  if (!(Number.isInteger(kpt) && kpt >= 1 && WGSL_CONSTANTS.WG * kpt <= 65535)) {
    throw new Error(`sort keysPerThread: an integer 1..${Math.floor(65535 / WGSL_CONSTANTS.WG)} (16-bit digit counters), got ${kpt}`);
  }
  return { SORT_PER_THREAD: kpt, SORT_PER_WG: WGSL_CONSTANTS.WG * kpt };
}

/** The WGSL text that replaces `//!constants` (`overrides`: some entries replaced). */
export function wgslConstants(overrides = {}) {
  return Object.entries({ ...WGSL_CONSTANTS, ...overrides }).map(([k, v]) => `const ${k}: u32 = ${v}u;`).join('\n');
}
