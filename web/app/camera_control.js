// The viewer's camera: a default orbit around the performer, stream views ("view:I"),
// camera JSON (docs/FORMAT.md section 8, the headless viewer's camera files), and the
// interaction (docs/BROWSER.md "Controls"):
//
//   mouse   left-drag orbit around the target, right-drag / middle-drag / shift+left-drag pan,
//           wheel zoom (distance to the target), double-click re-centre (see recentre())
//   touch   one finger orbits, two fingers pinch-zoom and pan together, double-tap re-centre
//   (Pointer Events; the canvas has touch-action: none)
//
// Every gesture works on an explicit orbit {azimuth, elevation, distance, target, fovY}
// (camera.js orbitCamera: azimuth 0 looks from +z, 90 from +x, elevation positive from
// above). A stream view or a camera JSON is converted to that orbit when a gesture starts
// (toOrbit: same centre, same viewing direction, target on the optical axis at the
// performer's depth), so a drag continues from the picture on screen (a camera JSON's roll
// is dropped then).

import { cameraFromJSON, cameraToJSON, focal, fromStreamView, orbitCamera, parseOrbitSpec, quatToMatrix, resized } from "../camera.js";

const DEG = Math.PI / 180;
export const ORBIT_MARGIN = 1.25;
export const DEFAULT_ORBIT = { azimuth: 0, elevation: 10 };
/** Degrees of orbit per CSS pixel of drag (horizontal, vertical). */
export const ORBIT_DEG_PER_PX = [0.4, 0.3];
export const MAX_ELEVATION = 85;
/** Wheel: distance *= exp(deltaY * WHEEL_ZOOM) (deltaY in pixels). */
export const WHEEL_ZOOM = 0.0015;
const DOUBLE_TAP_MS = 350;
const DOUBLE_TAP_PX = 30;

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

const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));

/** Orbit parameters {azimuth, elevation, distance, target} that put a camera at `center`
 * looking at `target` (the inverse of orbitCamera). */
export function orbitFromPoints(center, target) {
  const o = [center[0] - target[0], center[1] - target[1], center[2] - target[2]];
  const distance = Math.hypot(o[0], o[1], o[2]) || 1e-6;
  const elevation = clamp(Math.asin(clamp(o[1] / distance, -1, 1)) / DEG, -89.9, 89.9);
  const azimuth = Math.atan2(o[0], o[2]) / DEG;
  return { azimuth, elevation, distance, target: target.slice() };
}

/** World point seen at pixel (u, v) of `cam` at camera depth z (pixel centres at +0.5). */
export function unproject(cam, u, v, z) {
  const r = quatToMatrix(cam.rotation);
  const [fx, fy] = focal(cam);
  const x = ((u - cam.width / 2) / fx) * z;
  const y = ((v - cam.height / 2) / fy) * z;
  return [0, 1, 2].map((i) => cam.center[i] + r[3 * i] * x + r[3 * i + 1] * y + r[3 * i + 2] * z);
}

export class CameraControl {
  constructor() {
    this.kind = "orbit"; // "orbit" | "view" | "json"
    this.orbit = { ...DEFAULT_ORBIT, distance: null, target: null, fovY: null };
    this.viewIndex = 0;
    this.json = null;
    this.frame = null; // performerFrame of the stream
    this.cameras = null;
    this.headerTarget = null; // the stream header's extra.target, when it has one
    this.version = 0;
    this.interacting = false;
    this.onGesture = null; // (kind) called when a user gesture starts: "orbit" | "pan" | "zoom"
    this.onDoubleClick = null; // (clientX, clientY) for re-centring (the app picks the depth)
  }

  /** Learn the performer's position from a frame's cameras (once per stream). */
  learn(cameras, ranges) {
    if (this.frame) return;
    this.frame = performerFrame(cameras, ranges);
    const t = this.headerTarget;
    if (Array.isArray(t) && t.length === 3 && t.every(Number.isFinite)) {
      // the stream header's extra.target (tele360 import-ply), as the headless viewer
      const cams = cameras ? Math.floor(cameras.length / 9) : 0;
      let d = 0;
      for (let i = 0; i < cams; i++) d += Math.hypot(cameras[9 * i + 4] - t[0], cameras[9 * i + 5] - t[1], cameras[9 * i + 6] - t[2]);
      this.frame.target = t.slice();
      if (cams && d > 0) Object.assign(this.frame, { cameraDistance: d / cams, distance: ORBIT_MARGIN * d / cams });
    }
    this.cameras = cameras;
    this.version++;
  }

  updateStreamCameras(cameras) {
    this.cameras = cameras;
  }

  /** Forget the stream (a new header): the performer frame is learnt again. */
  reset() {
    this.frame = null;
  }

  get viewCount() {
    return this.cameras ? Math.floor(this.cameras.length / 9) : 0;
  }

  /** spec: camera JSON (object or string), "orbit:AZ,EL[,DIST[,FOVY]]", "view:I" or "default". */
  set(spec) {
    if (spec === null || spec === undefined || spec === "default" || spec === "") {
      this.kind = "orbit";
      this.orbit = { ...DEFAULT_ORBIT, distance: null, target: null, fovY: null };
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
      const o4 = /^orbit:\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*(?:,\s*([\d.]*)\s*(?:,\s*([\d.]+)\s*)?)?$/.exec(s);
      if (o4) {
        this.kind = "orbit";
        // no DIST: the headless viewer's default, the stream cameras' mean distance
        this.orbit = { azimuth: Number(o4[1]), elevation: Number(o4[2]), distance: o4[3] ? Number(o4[3]) : null,
          target: null, fovY: o4[4] ? Number(o4[4]) * DEG : null, specDistance: !o4[3] };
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
        distance: spec.distance === undefined || spec.distance === null ? null : Number(spec.distance),
        target: spec.target ? spec.target.map(Number) : null, fovY: spec.fovY === undefined || spec.fovY === null ? null : Number(spec.fovY) };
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
    const o = this.resolvedOrbit();
    return cameraToJSON(orbitCamera(o.azimuth, o.elevation, o.distance, o.target, o.fovY, width, height));
  }

  frameOrDefault() {
    return this.frame || { target: [0, 0.9, 0], distance: 3, fovY: 40 * DEG };
  }

  /** The orbit in effect (nulls filled in from the performer frame). */
  resolvedOrbit() {
    const f = this.frameOrDefault();
    const o = this.orbit;
    const d = o.distance ?? (o.specDistance && f.cameraDistance ? f.cameraDistance : f.distance);
    return { azimuth: o.azimuth, elevation: o.elevation, distance: d,
      target: (o.target ?? f.target).slice(), fovY: o.fovY ?? f.fovY };
  }

  describe() {
    if (this.kind === "view") return `view:${this.viewIndex}`;
    if (this.kind === "json") return "camera JSON";
    const o = this.resolvedOrbit();
    return `orbit:${o.azimuth.toFixed(1)},${o.elevation.toFixed(1)},${o.distance.toFixed(2)}`;
  }

  /** {kind, view, azimuth, elevation, distance, target, fovY} (orbit values only for orbit). */
  info() {
    const out = { kind: this.kind, spec: this.describe() };
    if (this.kind === "view") out.view = this.viewIndex;
    if (this.kind === "orbit") Object.assign(out, this.resolvedOrbit());
    return out;
  }

  /** Make the current camera an explicit orbit with the same pose (see the header). */
  toOrbit(width = 512, height = 512) {
    if (this.kind === "orbit") {
      this.orbit = this.resolvedOrbit();
      return;
    }
    const cam = this.camera(width, height);
    if (!cam) {
      this.kind = "orbit";
      return;
    }
    const f = this.frameOrDefault();
    const r = quatToMatrix(cam.rotation);
    const fwd = [r[2], r[5], r[8]];
    const c = cam.center;
    let t = (f.target[0] - c[0]) * fwd[0] + (f.target[1] - c[1]) * fwd[1] + (f.target[2] - c[2]) * fwd[2];
    if (!(t > 1e-3)) t = f.distance;
    const target = [c[0] + fwd[0] * t, c[1] + fwd[1] * t, c[2] + fwd[2] * t];
    this.orbit = { ...orbitFromPoints(c, target), fovY: cam.fov[1] };
    this.kind = "orbit";
    this.version++;
  }

  // ---- camera moves (all on the orbit) ------------------------------------------------
  orbitBy(dAzimuth, dElevation) {
    const o = this.orbit;
    o.azimuth = ((((o.azimuth + dAzimuth) % 360) + 540) % 360) - 180;
    o.elevation = clamp(o.elevation + dElevation, -MAX_ELEVATION, MAX_ELEVATION);
    this.version++;
  }

  distanceLimits() {
    const base = this.frameOrDefault().distance;
    return [0.02 * base, 50 * base];
  }

  zoomBy(factor) {
    const o = this.orbit;
    const [lo, hi] = this.distanceLimits();
    o.distance = clamp((o.distance ?? this.frameOrDefault().distance) * factor, lo, hi);
    this.version++;
  }

  /** Move the target (and the camera with it) so the scene follows a drag of (dx, dy)
   * pixels on a canvas `heightPx` pixels high ("grab" panning). */
  panBy(dx, dy, heightPx) {
    const o = this.resolvedOrbit();
    const cam = orbitCamera(o.azimuth, o.elevation, o.distance, o.target, o.fovY, 100, 100);
    const r = quatToMatrix(cam.rotation);
    const perPx = (2 * o.distance * Math.tan(o.fovY / 2)) / Math.max(1, heightPx);
    const t = o.target;
    for (let i = 0; i < 3; i++) t[i] -= (r[3 * i] * dx + r[3 * i + 1] * dy) * perPx;
    this.orbit = o;
    this.version++;
  }

  /** Re-centre: keep the camera where it is and turn it to look at `point`, which becomes
   * the orbit target (the app passes the depth picked under a double-click, else the
   * performer centre). */
  recentre(point, width = 512, height = 512) {
    const cam = this.camera(width, height);
    const fovY = cam ? cam.fov[1] : this.frameOrDefault().fovY;
    const center = cam ? cam.center : orbitCamera(0, 10, 3, point, fovY, 1, 1).center;
    this.orbit = { ...orbitFromPoints(center, point), fovY };
    this.kind = "orbit";
    this.version++;
  }

  /** Back to the default orbit around the performer (what the page shows without ?camera). */
  resetView() {
    this.set("default");
  }

  // ---- input ----------------------------------------------------------------------------
  /** Pointer / wheel / double-click handling on `canvas`; onChange() after every change. */
  attach(canvas, onChange) {
    if (this.detach) this.detach();
    const pointers = new Map(); // pointerId -> {x, y, type}
    let mode = null; // "orbit" | "pan" | "touch2"
    let last2 = null; // {d, mx, my} of the two touch pointers
    let lastTap = null; // {t, x, y} for double-tap
    let moved = 0;
    const size = () => {
      const r = canvas.getBoundingClientRect();
      return { w: canvas.width || r.width, h: canvas.height || r.height, cssW: r.width || 1, cssH: r.height || 1 };
    };
    const begin = (kind) => {
      if (this.kind !== "orbit") {
        const s = size();
        this.toOrbit(s.w, s.h);
      } else {
        this.orbit = this.resolvedOrbit();
      }
      this.interacting = true;
      if (this.onGesture) this.onGesture(kind);
    };
    const two = () => {
      const [a, b] = [...pointers.values()];
      return { d: Math.hypot(a.x - b.x, a.y - b.y), mx: (a.x + b.x) / 2, my: (a.y + b.y) / 2 };
    };
    let pending = null; // the gesture starts (toOrbit) at the first movement, not at a click
    const down = (e) => {
      if (pointers.size >= 2 && !pointers.has(e.pointerId)) return; // a third finger: ignored
      pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, type: e.pointerType || "mouse" });
      try { canvas.setPointerCapture(e.pointerId); } catch (_) { /* synthetic event */ }
      moved = 0;
      if (pointers.size === 2) {
        mode = "touch2";
        last2 = two();
      } else {
        const panButton = e.button === 1 || e.button === 2 || e.shiftKey || e.ctrlKey || e.metaKey;
        mode = (e.pointerType || "mouse") !== "touch" && panButton ? "pan" : "orbit";
      }
      pending = mode === "touch2" ? "zoom" : mode;
      if (e.cancelable) e.preventDefault();
    };
    const move = (e) => {
      const p = pointers.get(e.pointerId);
      if (!p) return;
      const dx = e.clientX - p.x;
      const dy = e.clientY - p.y;
      p.x = e.clientX;
      p.y = e.clientY;
      if (!dx && !dy) return;
      moved += Math.abs(dx) + Math.abs(dy);
      if (pending) {
        begin(pending);
        pending = null;
      }
      const s = size();
      const k = s.h / s.cssH; // CSS px -> canvas px
      if (mode === "touch2" && pointers.size === 2) {
        const now = two();
        if (last2 && now.d > 1 && last2.d > 1) this.zoomBy(last2.d / now.d);
        if (last2) this.panBy((now.mx - last2.mx) * k, (now.my - last2.my) * k, s.h);
        last2 = now;
      } else if (mode === "pan") {
        this.panBy(dx * k, dy * k, s.h);
      } else if (mode === "orbit") {
        this.orbitBy(-dx * ORBIT_DEG_PER_PX[0], dy * ORBIT_DEG_PER_PX[1]);
      } else {
        return;
      }
      onChange("move");
    };
    const up = (e) => {
      const p = pointers.get(e.pointerId);
      if (!p) return;
      pointers.delete(e.pointerId);
      try { canvas.releasePointerCapture(e.pointerId); } catch (_) { /* synthetic event */ }
      if (pointers.size === 1) {
        mode = "orbit"; // the remaining finger keeps orbiting from where it is
        last2 = null;
      } else if (pointers.size === 0) {
        mode = null;
        pending = null;
        this.interacting = false;
        if (p.type === "touch" && e.type === "pointerup" && moved < 10) {
          const now = performance.now();
          if (lastTap && now - lastTap.t < DOUBLE_TAP_MS && Math.hypot(e.clientX - lastTap.x, e.clientY - lastTap.y) < DOUBLE_TAP_PX) {
            lastTap = null;
            if (this.onDoubleClick) this.onDoubleClick(e.clientX, e.clientY);
          } else {
            lastTap = { t: now, x: e.clientX, y: e.clientY };
          }
        }
        onChange("end");
      }
    };
    const wheel = (e) => {
      e.preventDefault();
      begin("zoom");
      this.interacting = false;
      const px = e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? 400 : 1;
      this.zoomBy(Math.exp(clamp(e.deltaY * px, -500, 500) * WHEEL_ZOOM));
      onChange("wheel");
    };
    const dbl = (e) => {
      e.preventDefault();
      if (this.onDoubleClick) this.onDoubleClick(e.clientX, e.clientY);
    };
    const menu = (e) => e.preventDefault();
    const opts = { passive: false };
    canvas.addEventListener("pointerdown", down, opts);
    canvas.addEventListener("pointermove", move);
    canvas.addEventListener("pointerup", up);
    canvas.addEventListener("pointercancel", up);
    canvas.addEventListener("wheel", wheel, opts);
    canvas.addEventListener("dblclick", dbl);
    canvas.addEventListener("contextmenu", menu);
    this.detach = () => {
      canvas.removeEventListener("pointerdown", down, opts);
      canvas.removeEventListener("pointermove", move);
      canvas.removeEventListener("pointerup", up);
      canvas.removeEventListener("pointercancel", up);
      canvas.removeEventListener("wheel", wheel, opts);
      canvas.removeEventListener("dblclick", dbl);
      canvas.removeEventListener("contextmenu", menu);
      this.detach = null;
    };
  }
}
