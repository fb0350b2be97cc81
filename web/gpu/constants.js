// Constants shared by the JS passes and the WGSL shaders, written once here. WGSL sources
// get them through the line `//!constants` (util.js substitutes `const NAME: u32 = Vu;` for
// every entry of WGSL_CONSTANTS), so a block size changed here changes both sides.

export const WGSL_CONSTANTS = Object.freeze({
  WG: 256,              // threads per workgroup, every compute pass
  SCAN_PER_THREAD: 4,   // scan.wgsl: elements per thread
  SCAN_PER_WG: 1024,    //   = WG * SCAN_PER_THREAD
  SORT_PER_THREAD: 8,   // sort.wgsl: keys per thread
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

/** The WGSL text that replaces `//!constants`. */
export function wgslConstants() {
  return Object.entries(WGSL_CONSTANTS).map(([k, v]) => `const ${k}: u32 = ${v}u;`).join('\n');
}
