// WebGPU adapter/device for the splat pipeline, with the limits it needs and a capacity
// plan: how many Gaussians fit the device's buffer limits, and whether the paper profile
// (6 views of 1024 x 1024, ~900K Gaussians typical, 6.3M pixels worst case) fits.
import { LSB_ROWS } from './constants.js';
import { CODE_WORDS, GAUSS_BYTES } from './reassemble.js';

// Bytes per Gaussian of every per-Gaussian buffer (for the total-memory estimate):
// codes 24, float Gaussians 64, splats 48, keys+values 2 x 8 (ping-pong).
export const SPLAT_BYTES = 48;
export const BYTES_PER_GAUSSIAN = CODE_WORDS * 4 + GAUSS_BYTES + SPLAT_BYTES + 16;
// The largest single per-Gaussian binding (float Gaussians): what maxStorageBufferBindingSize caps.
export const LARGEST_STRIDE = Math.max(GAUSS_BYTES, SPLAT_BYTES, CODE_WORDS * 4);

export const PAPER_PROFILE = { views: 6, tileWidth: 1024, tileHeight: 1024, typicalGaussians: 900_000 };

/** Request an adapter and a device with the adapter's largest buffer limits and the
 *  optional features we use (float32-blendable for an RGBA32F target like the Python
 *  renderer's, timestamp-query). Throws with a readable reason when WebGPU is missing. */
export async function createDevice({ powerPreference = 'high-performance', onError } = {}) {
  if (!globalThis.navigator?.gpu) {
    throw new Error('WebGPU is not available (navigator.gpu missing: needs a secure context and a WebGPU browser)');
  }
  const adapter = await navigator.gpu.requestAdapter({ powerPreference });
  if (!adapter) throw new Error('WebGPU: no adapter (requestAdapter returned null)');
  const want = ['float32-blendable', 'timestamp-query'];
  const requiredFeatures = want.filter((f) => adapter.features.has(f));
  const L = adapter.limits;
  const requiredLimits = {
    maxStorageBufferBindingSize: L.maxStorageBufferBindingSize,
    maxBufferSize: L.maxBufferSize,
    maxStorageBuffersPerShaderStage: Math.min(L.maxStorageBuffersPerShaderStage, 10),
    maxComputeWorkgroupStorageSize: L.maxComputeWorkgroupStorageSize,
    maxComputeWorkgroupsPerDimension: L.maxComputeWorkgroupsPerDimension,
  };
  if (L.maxStorageBuffersPerShaderStage < 7) {
    throw new Error(`WebGPU: need 7 storage buffers per shader stage, the adapter has ${L.maxStorageBuffersPerShaderStage}`);
  }
  const device = await adapter.requestDevice({ requiredFeatures, requiredLimits });
  device.addEventListener?.('uncapturederror', (e) => {
    const msg = `WebGPU error: ${e.error?.message ?? e}`;
    console.error(msg);
    onError?.(msg);
  });
  device.lost?.then((info) => console.error(`WebGPU device lost: ${info.reason} ${info.message}`));
  const info = adapter.info ?? {};
  return { adapter, device, info: { vendor: info.vendor, architecture: info.architecture, description: info.description } };
}

let shared = null; // {promise, device}: the page's one device for every embedded player

/** One device for the whole page (several <tele360-player> elements share it: one GPU
 *  process context, one set of limits): the first call creates it, later calls get the same
 *  one until it is lost, then the next call creates another. onError: this caller's
 *  uncaptured-error callback. */
export async function sharedDevice({ onError } = {}) {
  if (!shared) {
    const entry = { promise: createDevice() };
    shared = entry;
    entry.promise.then((made) => made.device.lost?.then(() => { if (shared === entry) shared = null; }),
      () => { if (shared === entry) shared = null; });
  }
  const made = await shared.promise;
  if (onError) made.device.addEventListener?.('uncapturederror', (e) => onError(`WebGPU error: ${e.error?.message ?? e}`));
  return made;
}

/** Capacity plan for a stream layout on `device`:
 *  {pixels, maxGaussians, fitsWorstCase, fitsTypical, bytesWorstCase, message}.
 *  maxGaussians = what the binding/buffer limits (and an optional memory budget in bytes)
 *  allow; the pipeline caps the drawn count at it and says so. */
export function planCapacity(device, { views, tileWidth, tileHeight }, { memoryBudget = Infinity } = {}) {
  const L = device.limits;
  const pixels = views * tileWidth * tileHeight;
  const binding = Math.min(L.maxStorageBufferBindingSize, L.maxBufferSize);
  const byLimit = Math.floor(binding / LARGEST_STRIDE);
  const byBudget = Math.floor(memoryBudget / BYTES_PER_GAUSSIAN);
  const maxGaussians = Math.max(1, Math.min(pixels, byLimit, byBudget));
  // canvases: MSB 3H x NW, LSB 3 planes of 5H x NW (one buffer) must fit one binding too
  const lsbBytes = 3 * LSB_ROWS * tileHeight * views * tileWidth;
  const canvasesFit = lsbBytes <= binding;
  const bytesWorstCase = pixels * BYTES_PER_GAUSSIAN;
  const fitsWorstCase = maxGaussians >= pixels && canvasesFit;
  const typical = Math.min(pixels, PAPER_PROFILE.typicalGaussians);
  const fitsTypical = maxGaussians >= typical && canvasesFit;
  let message = '';
  if (!canvasesFit) {
    message = `LSB canvas (${(lsbBytes / 2 ** 20).toFixed(0)} MiB) exceeds this GPU's buffer limit (${(binding / 2 ** 20).toFixed(0)} MiB)`;
  } else if (!fitsWorstCase) {
    message = `this GPU holds at most ${maxGaussians.toLocaleString()} Gaussians (buffer limit ${(binding / 2 ** 20).toFixed(0)} MiB`
      + `${Number.isFinite(memoryBudget) ? `, budget ${(memoryBudget / 2 ** 20).toFixed(0)} MiB` : ''}); `
      + `frames with more (up to ${pixels.toLocaleString()} pixels) are drawn capped`;
  }
  return { pixels, maxGaussians, fitsWorstCase, fitsTypical, canvasesFit, bytesWorstCase, bindingLimit: binding, message };
}
