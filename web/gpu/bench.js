// Benchmark helper: synthetic canvases of a profile's size through the GPU pipeline, then
// per-stage GPU times (pipeline.timeStages). For benchmarks/ and manual runs, e.g. in the
// console: (await import('/web/gpu/bench.js')).runBenchmark({views: 6, tileWidth: 1024, tileHeight: 1024})
import { lookAt } from '../camera.js';
import { createSplatPipeline } from './pipeline.js';

/** Deterministic pseudo-random bytes (xorshift32). */
function rng(seed) {
  let s = seed >>> 0 || 1;
  return () => { s ^= s << 13; s >>>= 0; s ^= s >>> 17; s ^= s << 5; s >>>= 0; return s; };
}

/** Canvases (MSB 3H x NW, LSB [Y, U, V] 5H x NW) with `density` of the pixels valid, codes
 *  spread over the whole range box, scales in a small band of codes (so splats stay a few
 *  pixels wide), opaque-ish. */
export function syntheticPlanes({ views, tileWidth: w, tileHeight: h, density = 0.15, seed = 1, scaleCodes = [40, 90] }) {
  const nw = views * w;
  const msb = new Uint8Array(3 * h * nw);
  const lsb = [0, 1, 2].map(() => new Uint8Array(5 * h * nw));
  const r = rng(seed);
  const thresh = Math.floor(density * 2 ** 32);
  let count = 0;
  for (let v = 0; v < views; v++) {
    for (let y = 0; y < h; y++) {
      for (let x = 0; x < w; x++) {
        if (r() >= thresh) continue;
        count++;
        const c = v * w + x;
        const at = (row) => (row * h + y) * nw + c;
        msb[at(0)] = 1 + (r() % 255);
        msb[at(1)] = r() & 255;
        msb[at(2)] = r() & 255;
        for (let ch = 0; ch < 3; ch++) {
          lsb[ch][at(0)] = r() & 255;
          lsb[ch][at(1)] = scaleCodes[0] + (r() % (scaleCodes[1] - scaleCodes[0]));
          lsb[ch][at(2)] = 1 + (r() % 255);
          lsb[ch][at(3)] = r() & 255;
        }
        lsb[0][at(4)] = r() & 255;
        lsb[1][at(4)] = 128 + (r() & 127);
      }
    }
  }
  return { msb, lsb, count };
}

/** Run the pipeline on synthetic data: {stats, times (ms per frame per stage), setPlanesMs,
 *  count}. Ranges: a 2 x 2 x 2 box around (0, 1, 0), log scales [-7, -2]. */
export async function runBenchmark({ views = 4, tileWidth = 512, tileHeight = 512, density = 0.15, nFrames = 5,
  width = 1024, height = 1024, device, seed = 1 } = {}) {
  const t0 = performance.now();
  const { msb, lsb, count } = syntheticPlanes({ views, tileWidth, tileHeight, density, seed });
  const genMs = performance.now() - t0;
  const r = await createSplatPipeline({ device, views, tileWidth, tileHeight, fold: true, background: [0, 0, 0] });
  const meta = { frameIndex: 0, ranges: new Float32Array([-1, 0, -1, 1, 2, 1, -7, -2]), cameras: new Float32Array(9 * views) };
  await r.setPlanes(msb, lsb, meta); // warm-up (pipeline compilation, capacity growth)
  const t1 = performance.now();
  await r.setPlanes(msb, lsb, meta);
  const setPlanesMs = performance.now() - t1;
  const cam = lookAt([0, 1, 3.5], [0, 1, 0], [0, 1, 0], 40 * Math.PI / 180, width, height);
  await r.capturePixels(cam);
  const times = await r.timeStages(nFrames, cam);
  const stats = { ...r.stats, plan: undefined };
  r.destroy();
  return { count, genMs, setPlanesMs, times, stats, profile: { views, tileWidth, tileHeight, density, width, height } };
}
