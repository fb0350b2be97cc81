// The browser viewer's light-field quilt display (docs/BROWSER.md "Quilt and WebXR"):
//
//   /view/STREAM?display=quilt&cols=8&rows=6&cone=40[&quilt_size=4096x4096]
//
// Every stream frame is drawn as one quilt (web/quilt_camera.js: the Looking Glass order and
// off-axis cameras, the same as `tele360 snapshot --quilt`): the frame is reassembled ONCE,
// then each of the N views gets its own preprocess + depth sort + draw (pipeline.render's
// composite viewports, one per tile). One shared sort would be exact (the views differ by a
// slide perpendicular to the common forward axis: every Gaussian's view depth z, the sort
// key, is the same in all of them) but needs per-view culling in the draw: not done yet.
// The canvas shows the quilt image itself; "Full screen" (or the 'q' key) puts it on a whole
// screen, e.g. a Looking Glass running as a second monitor with its quilt player.
import { DEFAULT_CONE_DEG, checkCone, parseQuilt, quiltCameras, quiltLayout, tileOrigin } from "../quilt_camera.js";
import { encodePNG } from "../gpu/pipeline.js";

/** The quilt settings of a page URL, or null when ?display is not "quilt". Throws on bad values. */
export function quiltConfig(search = location.search) {
  const p = new URLSearchParams(search);
  if ((p.get("display") || "").toLowerCase() !== "quilt") return null;
  const [cols, rows] = parseQuilt(`${p.get("cols") || 8}x${p.get("rows") || 6}`);
  const cone = checkCone(p.get("cone") ?? DEFAULT_CONE_DEG);
  let size = null;
  if (p.get("quilt_size")) {
    const m = /^\s*(\d+)\s*(?:[xX]\s*(\d+))?\s*$/.exec(p.get("quilt_size"));
    if (!m) throw new Error(`bad quilt_size ${JSON.stringify(p.get("quilt_size"))}: expected WxH or S (pixels)`);
    size = [Number(m[1]), Number(m[2] || m[1])];
  }
  return { cols, rows, cone, size };
}

export class QuiltDisplay {
  /** The app's quilt mode from its URL; null (and a notice) when off or invalid. */
  static fromPage(app) {
    try {
      const cfg = quiltConfig();
      return cfg ? new QuiltDisplay(app, cfg) : null;
    } catch (e) {
      app.ui.notice("quilt", `Ignoring ?display=quilt: ${e.message}`);
      return null;
    }
  }

  constructor(app, { cols, rows, cone, size = null }) {
    this.app = app;
    this.cols = cols;
    this.rows = rows;
    this.cone = cone;
    this.size = size; // fixed canvas size (quilt_size), else the canvas's own
    if (typeof document !== "undefined") this.addFullscreenButton();
  }

  /** The zero-parallax point: the orbit target (as `tele360 snapshot --quilt`). */
  focus() {
    const c = this.app.cam;
    return c.kind === "orbit" ? c.resolvedOrbit().target : c.frameOrDefault().target;
  }

  info() {
    return { cols: this.cols, rows: this.rows, cone: this.cone, size: this.size, focus: this.focus() };
  }

  layout(width, height) {
    return quiltLayout(this.cols, this.rows, [width, height]);
  }

  /** pipeline.render's views for the centre camera (JSON) at its size: one tile each. */
  views(center, width = center.width, height = center.height) {
    const L = this.layout(width, height);
    return quiltCameras(center, this.focus(), this.cols, this.rows, this.cone, [L.tileWidth, L.tileHeight]).map((camera, i) => {
      const [x, y] = tileOrigin(L, i);
      return { camera, x, y, width: L.tileWidth, height: L.tileHeight, view: i };
    });
  }

  /** The quilt of the current frame for `center` (JSON, its size = the quilt's) as a PNG
   * data URL: every tile through pipeline.capturePixels (the Python renderer's composite and
   * quantisation), leftover strips the background, as viewer_py/render/quilt.assemble. */
  async capture(center) {
    const pipeline = this.app.gpu.pipeline;
    const W = center.width, H = center.height;
    const rgba = new Uint8ClampedArray(W * H * 4);
    const bg = pipeline.background;
    for (let i = 0; i < W * H; i++) {
      for (let c = 0; c < 3; c++) rgba[4 * i + c] = Math.min(255, Math.max(0, Math.floor(bg[c] * 255 + 0.5)));
      rgba[4 * i + 3] = 255;
    }
    for (const v of this.views(center)) {
      const px = await pipeline.capturePixels(v.camera, v.width, v.height);
      for (let y = 0; y < v.height; y++) {
        rgba.set(px.rgba.subarray(y * v.width * 4, (y + 1) * v.width * 4), ((v.y + y) * W + v.x) * 4);
      }
    }
    return encodePNG(rgba, W, H);
  }

  addFullscreenButton() {
    const canvas = this.app.canvas;
    const parent = canvas && canvas.parentElement;
    if (!parent) return;
    const b = document.createElement("button");
    b.id = "tele360-quilt-fullscreen";
    b.textContent = "Full screen";
    b.title = `Show the ${this.cols}×${this.rows} quilt on the whole screen (q)`;
    b.style.cssText = "position:absolute;right:8px;top:8px;z-index:5";
    b.addEventListener("click", () => this.fullscreen());
    parent.appendChild(b);
    window.addEventListener("keydown", (e) => {
      if ((e.key === "q" || e.key === "Q") && !(e.target && /INPUT|SELECT|TEXTAREA/.test(e.target.tagName))) this.fullscreen();
    });
  }

  fullscreen() {
    const c = this.app.canvas;
    if (document.fullscreenElement) return document.exitFullscreen();
    if (!c.requestFullscreen) {
      this.app.notice("quilt", "This browser has no Fullscreen API: use its own full-screen mode (F11)");
      return null;
    }
    return c.requestFullscreen().catch((e) => this.app.notice("quilt", `Full screen refused: ${e.message}`));
  }
}
