// WebXR for the browser viewer (docs/BROWSER.md "Quilt and WebXR"): an immersive-vr session
// (immersive-ar where the device offers it) that draws the live stream once per eye with
// the XR views' own poses and projection matrices, on WebGPU through the WebXR/WebGPU
// binding (XRGPUBinding: Chrome 132+ with chrome://flags/#enable-experimental-web-platform-features).
// Where any piece is missing the viewer says which one (xrSupport().message) and stays 2D.
//
// The room: the stream's world is y-up with the performer standing on y = 0, in metres, so
// it is placed 1:1 in a "local-floor" reference space (y = 0 is the floor), translated so
// the performer's centre (the orbit target) stands PERFORMER_DISTANCE metres in front of
// where the session started (-z), facing the user (the stream's +z, azimuth 0, points at
// the user). Without local-floor ("local": the origin at the head) the floor is put
// STANDING_EYE_HEIGHT below it.
//
// XRView -> camera (xrViewToCamera; the inverse of the GL projection of camera.js cameras):
//   pose: view.transform.matrix (eye-to-reference, GL axes x right, y up, z backward),
//     moved into the stream world by the inverse placement; rotation = R_gl diag(1, -1, -1)
//     (OpenCV axes: y down, z forward), centre = the eye position;
//   projection P (column-major): fx = P[0] W / 2, fy = P[5] H / 2, fov = 2 atan(1 / P[0]),
//     2 atan(1 / P[5]), principal offset dx = -P[8] W / 2, dy = +P[9] H / 2 (a headset's
//     asymmetric per-eye frustum: the off-axis cameras of the quilt views).
import { cameraToJSON, makeCamera, matrixToQuat } from './camera.js';
import { createSplatPipeline } from './gpu/pipeline.js';

export const PERFORMER_DISTANCE = 1.5; // metres in front of the user
export const STANDING_EYE_HEIGHT = 1.6; // metres: the floor below a "local" space's origin

/** Stream world -> reference space: a translation [tx, ty, tz] (no rotation, scale 1). */
export function performerPlacement(target, { floor = true, distance = PERFORMER_DISTANCE } = {}) {
  return { translation: [-target[0], floor ? 0 : -STANDING_EYE_HEIGHT, -target[2] - distance] };
}

/** Camera JSON (stream world, OpenCV axes) of an XRView-like {transform: {matrix},
 *  projectionMatrix} rendered into a viewport of width x height. */
export function xrViewToCamera(view, width, height, placement = { translation: [0, 0, 0] }) {
  const m = view.transform.matrix; // column-major eye-to-reference
  const t = placement.translation;
  // columns x, y, z of R_gl; OpenCV: x, -y, -z. Row-major 3x3 for matrixToQuat.
  const r = [m[0], -m[4], -m[8], m[1], -m[5], -m[9], m[2], -m[6], -m[10]];
  const center = [m[12] - t[0], m[13] - t[1], m[14] - t[2]];
  const p = view.projectionMatrix;
  const fov = [2 * Math.atan(1 / p[0]), 2 * Math.atan(1 / p[5])];
  const offset = [-p[8] * width / 2, p[9] * height / 2];
  return cameraToJSON(makeCamera(matrixToQuat(r), center, fov, width, height, offset));
}

/** What this browser offers: {xr, vr, ar, binding, message} (message: why not, or ''). */
export async function xrSupport(nav = globalThis.navigator) {
  const out = { xr: !!(nav && nav.xr), vr: false, ar: false, binding: typeof globalThis.XRGPUBinding === 'function', message: '' };
  if (!out.xr) {
    out.message = 'WebXR is not available in this browser (no navigator.xr): use a WebXR browser (Chrome, Edge, '
      + 'Meta Quest Browser) over https:// or localhost';
    return out;
  }
  try { out.vr = await nav.xr.isSessionSupported('immersive-vr'); } catch (_) { out.vr = false; }
  try { out.ar = await nav.xr.isSessionSupported('immersive-ar'); } catch (_) { out.ar = false; }
  if (!out.vr && !out.ar) {
    out.message = 'No immersive WebXR device: connect a headset (or use a headset\'s browser) to enter VR / AR';
  } else if (!out.binding) {
    out.message = 'This browser has WebXR but not its WebGPU binding (XRGPUBinding), which the viewer draws with: '
      + 'Chrome 132+ has it behind chrome://flags/#enable-experimental-web-platform-features';
  }
  return out;
}

/** The XR session of a ViewerApp: its own xrCompatible GPU device and splat pipeline, fed
 *  with the app's latest frame, drawing each XR view into the projection layer. */
export class XRPresenter {
  constructor(app) {
    this.app = app;
    this.session = null;
    this.lastMessage = '';
  }

  /** Start a session ('immersive-vr' | 'immersive-ar'); resolves to {ok, message}. */
  async enter(mode = 'immersive-vr') {
    if (mode !== 'immersive-vr' && mode !== 'immersive-ar') throw new Error(`XR mode: 'immersive-vr' or 'immersive-ar', not ${mode}`);
    const sup = await xrSupport();
    const offered = mode === 'immersive-vr' ? sup.vr : sup.ar;
    let message = sup.message;
    if (!message && !offered) message = `This device offers no ${mode} session`;
    if (message) return this._refuse(message);
    try {
      await this._start(mode);
      return { ok: true, message: '' };
    } catch (e) {
      return this._refuse(`Could not start ${mode}: ${e && e.message ? e.message : e}`);
    }
  }

  _refuse(message) {
    this.lastMessage = message;
    this.app.notice('xr', message);
    return { ok: false, message };
  }

  async _start(mode) {
    const app = this.app;
    const h = app.state.header;
    if (!h || !app.renderLoop.lastFrame) throw new Error('no stream frame yet');
    const adapter = await navigator.gpu.requestAdapter({ xrCompatible: true });
    if (!adapter) throw new Error('no xrCompatible WebGPU adapter');
    const device = await adapter.requestDevice();
    const session = await navigator.xr.requestSession(mode, { requiredFeatures: ['webgpu'], optionalFeatures: ['local-floor'] });
    let floor = true;
    let space;
    try { space = await session.requestReferenceSpace('local-floor'); } catch (_) { floor = false; space = await session.requestReferenceSpace('local'); }
    const binding = new XRGPUBinding(session, device);
    const format = binding.getPreferredColorFormat();
    const layer = binding.createProjectionLayer({ colorFormat: format });
    session.updateRenderState({ layers: [layer] });
    const pipeline = await createSplatPipeline({
      device, views: h.views, tileWidth: h.tile_width, tileHeight: h.tile_height, fold: h.fold,
      background: mode === 'immersive-ar' ? [0, 0, 0] : app.config.background,
      shaderBase: app.config.shaders ? new URL(app.config.shaders, location.href).href : undefined,
      sortBackend: 'gpu', // only encodeView (synchronous, in the XR frame callback): the GPU sort
      onMessage: (text) => app.notice('xr', text),
    });
    const target = app.cam.frameOrDefault().target;
    Object.assign(this, { session, space, binding, layer, format, pipeline, placement: performerPlacement(target, { floor }), shown: null });
    session.addEventListener('end', () => { this.pipeline?.destroy(); this.session = null; });
    session.requestAnimationFrame((t, f) => this._frame(t, f));
  }

  async _frame(time, frame) {
    const s = this.session;
    if (!s) return;
    s.requestAnimationFrame((t, f) => this._frame(t, f));
    const m = this.app.renderLoop.lastFrame;
    if (m && m !== this.shown) { // the app's newest frame: one reassembly for both eyes
      this.shown = m;
      if (m.type === 'planes') this.pipeline.setPlanes(m.msb, m.lsb, m.meta);
      else this.pipeline.setDecoded({ count: m.count, maskBits: m.maskBits, planes: m.planes }, m.meta);
    }
    const pose = frame.getViewerPose(this.space);
    if (!pose) return;
    const p = this.pipeline, q = p.device.queue;
    pose.views.forEach((view, i) => {
      const sub = this.binding.getViewSubImage(this.layer, view);
      const vp = sub.viewport;
      const cam = xrViewToCamera(view, vp.width, vp.height, this.placement);
      const t = p.drawer.target(vp.width, vp.height, `xr${i}`);
      const out = sub.colorTexture.createView(sub.getViewDescriptor());
      const enc = p.device.createCommandEncoder({ label: `xr view ${i}` });
      p.encodeView(enc, p._camera(cam), t); // one preprocess + sort + draw per eye (own camera)
      p.drawer.encodeComposite(enc, t, out, this.format, p.background, {
        x: vp.x, y: vp.y, load: i > 0, outWidth: sub.colorTexture.width, outHeight: sub.colorTexture.height,
        bounds: p.pre.bounds, // this eye's drawn quads (its preprocess, just recorded)
      });
      q.submit([enc.finish()]); // one submission per view: the preprocess camera is a writeBuffer
    });
  }

  exit() {
    return this.session ? this.session.end() : Promise.resolve();
  }
}

/** "Enter VR" / "Enter AR" buttons beside the canvas, for what the browser offers; with
 *  nothing offered, only when asked for (?xr=1): an "Enter VR" whose click says why. */
export async function addXRButtons(app, presenter, always = new URLSearchParams(location.search).get('xr') === '1') {
  const parent = app.canvas && app.canvas.parentElement;
  if (!parent || typeof document === 'undefined') return null;
  const sup = await xrSupport();
  if (!sup.vr && !sup.ar && !always) return sup;
  const box = document.createElement('div');
  box.id = 'tele360-xr';
  box.style.cssText = 'position:absolute;right:8px;top:40px;z-index:5;display:flex;gap:4px';
  const add = (mode, label) => {
    const b = document.createElement('button');
    b.id = `tele360-xr-${mode === 'immersive-ar' ? 'ar' : 'vr'}`;
    b.textContent = label;
    b.title = sup.message || `Start a WebXR ${mode} session`;
    b.addEventListener('click', () => presenter.enter(mode));
    box.appendChild(b);
  };
  add('immersive-vr', 'Enter VR');
  if (sup.ar) add('immersive-ar', 'Enter AR');
  parent.appendChild(box);
  return sup;
}
