// The viewer's camera: a default orbit around the performer, stream views ("view:I"),
// camera JSON (docs/FORMAT.md section 8), and a minimal drag-to-orbit / wheel-to-zoom.
// (A full camera UI is a separate piece of work; this keeps the default useful.)

import { cameraFromJSON, cameraToJSON, fromStreamView, orbitCamera, parseOrbitSpec, quatToMatrix, resized } from "../camera.js";

const DEG = Math.PI / 180;
export const ORBIT_MARGIN = 1.25;

/** The point the stream's cameras look at: least-squares intersection of their optical
 * axes (ring cameras all aim at the performer). Falls back to the middle of the
 * quantization box, then the origin. Returns {target, distance, fovY}. */
export function performerFrame(cameras, ranges) {
  const n = cameras ? Math.floor(cameras.length / 9) : 0;
  let fovY = 40 * DEG;
  if (n >= 1 && Number.isFinite(cameras[8]) && cameras[8] > 0.05 && cameras[8] < 3) fovY = cameras[8];
  const mid = ranges ? [(ranges[0] + ranges[3]) / 2, (ranges[1] + ranges[4]) / 2, (ranges[2] + ranges[5]) / 2] : [0, 0, 0];
  if (n >= 2) {
    const A = [0, 0, 0, 0, 0, 0, 0, 0, 0];
    const b = [0, 0, 0];
    const centers = [];
    for (let i = 0; i < n; i++) {
      const q = Array.from(cameras.subarray ? cameras.subarray(9 * i, 9 * i + 4) : cameras.slice(9 * i, 9 * i + 4), Number);
      const c = [cameras[9 * i + 4], cameras[9 * i + 5], cameras[9 * i + 6]].map(Number);
      const r = quatToMatrix(q);
      const d = [r[2], r[5], r[8]]; // camera z axis (forward) in world coordinates
      centers.push(c);
      for (let a = 0; a < 3; a++) {
        for (let k = 0; k < 3; k++) {
          const m = (a === k ? 1 : 0) - d[a] * d[k];
          A[3 * a + k] += m;
          b[a] += m * c[k];
        }
      }
    }
    const t = solve3(A, b);
    if (t && t.every(Number.isFinite)) {
      let dist = 0;
      for (const c of centers) dist += Math.hypot(c[0] - t[0], c[1] - t[1], c[2] - t[2]);
      dist /= centers.length;
      // a little further out than the capture cameras, which frame the performer tightly
      if (dist > 1e-3) return { target: t, distance: ORBIT_MARGIN * dist, fovY, cameraDistance: dist };
    }
  }
  if (n === 1) {
    const c = [cameras[4], cameras[5], cameras[6]];
    return { target: mid, distance: Math.max(0.5, Math.hypot(c[0] - mid[0], c[1] - mid[1], c[2] - mid[2])), fovY };
  }
  const ext = ranges ? Math.max(ranges[3] - ranges[0], ranges[4] - ranges[1], ranges[5] - ranges[2]) : 2;
  return { target: mid, distance: Math.max(1, 1.5 * ext), fovY };
}

function solve3(A, b) {
  const [a, bb, c, d, e, f, g, h, i] = A;
  const det = a * (e * i - f * h) - bb * (d * i - f * g) + c * (d * h - e * g);
  if (!Number.isFinite(det) || Math.abs(det) < 1e-9) return null;
  const inv = [
    e * i - f * h, c * h - bb * i, bb * f - c * e,
    f * g - d * i, a * i - c * g, c * d - a * f,
    d * h - e * g, bb * g - a * h, a * e - bb * d,
  ].map((v) => v / det);
  return [0, 1, 2].map((r) => inv[3 * r] * b[0] + inv[3 * r + 1] * b[1] + inv[3 * r + 2] * b[2]);
}

export class CameraControl {
  constructor() {
    this.kind = "orbit"; // "orbit" | "view" | "json"
    this.orbit = { azimuth: 0, elevation: 10, distance: null, target: null, fovY: 40 * DEG };
    this.viewIndex = 0;
    this.json = null;
    this.frame = null; // performerFrame of the stream
    this.userDistance = false;
    this.version = 0;
  }

  /** Learn the performer's position from a frame's cameras (once per stream). */
  learn(cameras, ranges) {
    if (this.frame) return;
    this.frame = performerFrame(cameras, ranges);
    this.cameras = cameras;
    this.version++;
  }

  updateStreamCameras(cameras) {
    this.cameras = cameras;
  }

  reset() {
    this.frame = null;
  }

  /** spec: camera JSON (object or string), "orbit:AZ,EL,DIST", "view:I" or "default". */
  set(spec) {
    if (spec === null || spec === undefined || spec === "default" || spec === "") {
      this.kind = "orbit";
      this.orbit = { azimuth: 0, elevation: 10, distance: null, target: null, fovY: null };
      this.version++;
      return;
    }
    if (typeof spec === "string") {
      const s = spec.trim();
      const o = parseOrbitSpec(s);
      if (o) {
        this.kind = "orbit";
        this.orbit = { azimuth: o.azimuth, elevation: o.elevation, distance: o.distance, target: null, fovY: null };
        this.version++;
        return;
      }
      const v = /^view:\s*(\d+)$/.exec(s);
      if (v) {
        this.kind = "view";
        this.viewIndex = Number(v[1]);
        this.version++;
        return;
      }
      spec = JSON.parse(s); // camera JSON text; throws with the parser's reason
    }
    if (spec && typeof spec === "object" && ("azimuth" in spec || "elevation" in spec) && !("rotation" in spec)) {
      this.kind = "orbit";
      this.orbit = { azimuth: Number(spec.azimuth || 0), elevation: Number(spec.elevation || 0),
        distance: spec.distance === undefined ? null : Number(spec.distance),
        target: spec.target ? spec.target.map(Number) : null, fovY: spec.fovY === undefined ? null : Number(spec.fovY) };
      this.version++;
      return;
    }
    this.json = cameraToJSON(cameraFromJSON(spec));
    this.kind = "json";
    this.version++;
  }

  /** The current camera JSON at width x height (null before anything is known). */
  camera(width, height) {
    if (this.kind === "json") {
      const c = cameraFromJSON(this.json);
      return cameraToJSON(c.width === width && c.height === height ? c : resized(c, width, height));
    }
    if (this.kind === "view") {
      const cams = this.cameras;
      if (!cams) return null;
      const n = Math.floor(cams.length / 9);
      const i = Math.min(Math.max(0, this.viewIndex), n - 1);
      // The stream camera's pose and fov_y; fov_x follows the canvas aspect.
      const c = fromStreamView(cams, width, height, 9 * i);
      return cameraToJSON(resized(c, width, height));
    }
    const f = this.frame || { target: [0, 0.9, 0], distance: 3, fovY: 40 * DEG };
    const o = this.orbit;
    const cam = orbitCamera(o.azimuth, o.elevation, o.distance ?? f.distance, o.target ?? f.target, o.fovY ?? f.fovY, width, height);
    return cameraToJSON(cam);
  }

  describe() {
    if (this.kind === "view") return `view:${this.viewIndex}`;
    if (this.kind === "json") return "camera JSON";
    const f = this.frame;
    const d = this.orbit.distance ?? (f ? f.distance : 3);
    return `orbit:${this.orbit.azimuth.toFixed(1)},${this.orbit.elevation.toFixed(1)},${d.toFixed(2)}`;
  }

  /** Pointer drag / wheel on the canvas orbit the camera. onChange() is called after each. */
  attach(canvas, onChange) {
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY };
      try { canvas.setPointerCapture(e.pointerId); } catch (_) { /* synthetic event */ }
      if (this.kind !== "orbit") this.toOrbit();
    });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x;
      const dy = e.clientY - drag.y;
      drag = { x: e.clientX, y: e.clientY };
      this.orbit.azimuth = (this.orbit.azimuth - dx * 0.4) % 360;
      this.orbit.elevation = Math.max(-85, Math.min(85, this.orbit.elevation + dy * 0.3));
      this.version++;
      onChange();
    });
    const end = () => { drag = null; };
    canvas.addEventListener("pointerup", end);
    canvas.addEventListener("pointercancel", end);
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      if (this.kind !== "orbit") this.toOrbit();
      const f = this.frame || { distance: 3 };
      const d = this.orbit.distance ?? f.distance;
      this.orbit.distance = Math.max(0.3, Math.min(50, d * Math.exp(e.deltaY * 0.001)));
      this.version++;
      onChange();
    }, { passive: false });
  }

  toOrbit() {
    this.kind = "orbit";
    this.version++;
  }
}
