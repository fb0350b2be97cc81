// Preprocess pass (shaders/wgsl/preprocess.wgsl): float Gaussians + camera -> splats
// (mean, radius, depth, conic, opacity, colour), sort keys/values, instance count.
// Mirrors viewer_py/render/projection.py.
import { focal, principalOffset, worldToCam } from '../camera.js';
import { bindGroup, createBuffer, createShaderModule, dispatch, layout, STORAGE, UNIFORM } from './util.js';

export const NEAR_PLANE = 0.2; // projection.NEAR_PLANE
export const CLAMP_FOV = 1.3;
export const SPLAT_VEC4 = 3;

export class Preprocessor {
  static async create(device, shaderBase) {
    const module = await createShaderModule(device, 'preprocess.wgsl', shaderBase);
    return new Preprocessor(device, module);
  }

  constructor(device, module) {
    this.device = device;
    this.layout = layout(device, 'urrwwww', GPUShaderStage.COMPUTE, 'preprocess');
    this.pipe = device.createComputePipeline({
      layout: device.createPipelineLayout({ bindGroupLayouts: [this.layout] }),
      compute: { module, entryPoint: 'preprocess' },
    });
    this.params = createBuffer(device, 96, UNIFORM(), 'preprocess params'); // + principal offset (quilt views)
    this.capacity = 0;
    this.splats = null;
    this.bg = null;
  }

  setCapacity(capacity) {
    if (capacity === this.capacity) return;
    this.splats?.destroy();
    this.capacity = capacity;
    this.splats = createBuffer(this.device, capacity * SPLAT_VEC4 * 16, STORAGE(), 'splats');
    this.bg = null;
  }

  /** Buffers: gauss (reassemble), total (GPU count), keys/values (sorter input), draw args. */
  bind({ gauss, total, keys, values, drawArgs }) {
    this.bg = bindGroup(this.device, this.layout, [this.params, gauss, total, this.splats, keys, values, drawArgs]);
  }

  writeCamera(cam, n) {
    const v = worldToCam(cam);
    const [fx, fy] = focal(cam);
    const buf = new ArrayBuffer(96);
    const f = new Float32Array(buf);
    const u = new Uint32Array(buf);
    f.set(v.slice(0, 12), 0);
    f.set([fx, fy, CLAMP_FOV * Math.tan(cam.fov[0] / 2), CLAMP_FOV * Math.tan(cam.fov[1] / 2), cam.width, cam.height], 12);
    u[18] = n;
    f[19] = NEAR_PLANE;
    f.set(principalOffset(cam), 20); // off-axis quilt views (web/quilt_camera.js)
    this.device.queue.writeBuffer(this.params, 0, buf);
  }

  /** Record the preprocess of n Gaussians (n <= capacity) for `cam` (camera.js object).
   *  The instance count in drawArgs must be zeroed before (the pipeline does it). */
  encode(encoder, cam, n) {
    this.writeCamera(cam, n);
    if (n === 0) return;
    const pass = encoder.beginComputePass({ label: 'preprocess' });
    pass.setPipeline(this.pipe);
    pass.setBindGroup(0, this.bg);
    dispatch(pass, this.device, Math.ceil(n / 256));
    pass.end();
  }

  destroy() {
    this.splats?.destroy();
    this.params.destroy();
  }
}
