// Cameras, in the stream's convention (docs/FORMAT.md section 8 "Cameras").
//
// MIRRORS viewer_py/render/camera.py: the same JSON, the same quaternion <-> matrix
// formulas, the same lookAt / orbit math (float64 here as there), so a shareable browser
// link and a Python CI snapshot show the same picture. Change both together.
//
// Convention: the world is y-up (the performer stands on y = 0); camera axes are OpenCV's
// (x right, y down, z forward); rotation = camera-to-world quaternion (w, x, y, z); center
// = camera centre in world coordinates; fov = (x, y) in radians; principal point at the
// image centre, unless principal_offset [dx, dy] (pixels) moves it to (W/2 + dx, H/2 + dy):
// an off-axis camera, as the views of a light-field quilt (web/quilt_camera.js). JSON:
//   {"rotation": [w, x, y, z], "center": [x, y, z], "fov": [fx, fy], "width": 1024, "height": 1024}
//   (+ "principal_offset": [dx, dy] when off-axis; omitted when [0, 0])
//
// Matrices here are row-major arrays of 9 (3x3) or 16 (4x4) numbers: m[r * 3 + c].

const DEG = Math.PI / 180;

/** Rotation matrix (row-major 9) of a (w,x,y,z) quaternion, normalised here. */
export function quatToMatrix(q) {
  let [w, x, y, z] = q.map(Number);
  const n = Math.sqrt(w * w + x * x + y * y + z * z);
  if (n === 0) throw new Error('zero quaternion');
  w /= n; x /= n; y /= n; z /= n;
  return [
    1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
  ];
}

/** (w,x,y,z) quaternion of a rotation matrix (row-major 9), w >= 0. */
export function matrixToQuat(m) {
  const M = (r, c) => m[r * 3 + c];
  const t = M(0, 0) + M(1, 1) + M(2, 2);
  let q;
  if (t > 0) {
    const s = Math.sqrt(t + 1.0) * 2;
    q = [0.25 * s, (M(2, 1) - M(1, 2)) / s, (M(0, 2) - M(2, 0)) / s, (M(1, 0) - M(0, 1)) / s];
  } else if (M(0, 0) > M(1, 1) && M(0, 0) > M(2, 2)) {
    const s = Math.sqrt(1.0 + M(0, 0) - M(1, 1) - M(2, 2)) * 2;
    q = [(M(2, 1) - M(1, 2)) / s, 0.25 * s, (M(0, 1) + M(1, 0)) / s, (M(0, 2) + M(2, 0)) / s];
  } else if (M(1, 1) > M(2, 2)) {
    const s = Math.sqrt(1.0 + M(1, 1) - M(0, 0) - M(2, 2)) * 2;
    q = [(M(0, 2) - M(2, 0)) / s, (M(0, 1) + M(1, 0)) / s, 0.25 * s, (M(1, 2) + M(2, 1)) / s];
  } else {
    const s = Math.sqrt(1.0 + M(2, 2) - M(0, 0) - M(1, 1)) * 2;
    q = [(M(1, 0) - M(0, 1)) / s, (M(0, 2) + M(2, 0)) / s, (M(1, 2) + M(2, 1)) / s, 0.25 * s];
  }
  const n = Math.hypot(...q);
  q = q.map((v) => v / n);
  return q[0] >= 0 ? q : q.map((v) => -v);
}

// ---- small vector helpers (float64) ----------------------------------------------------
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const normalize = (a) => scale(a, 1 / norm(a));

/** A camera object: {rotation: [w,x,y,z], center: [x,y,z], fov: [fx, fy], width, height}
 *  (+ principal_offset [dx, dy] pixels when off-axis). */
export function makeCamera(rotation, center, fov, width, height, principalOffset = null) {
  const cam = {
    rotation: Array.from(rotation, Number), center: Array.from(center, Number),
    fov: [Number(fov[0]), Number(fov[1])], width: Math.trunc(width), height: Math.trunc(height),
  };
  if (principalOffset && (principalOffset[0] || principalOffset[1])) {
    cam.principal_offset = [Number(principalOffset[0]), Number(principalOffset[1])];
  }
  return cam;
}

/** [dx, dy]: the principal point's offset from the image centre, pixels ([0, 0]: on-axis). */
export function principalOffset(cam) {
  return cam.principal_offset ? [Number(cam.principal_offset[0]), Number(cam.principal_offset[1])] : [0, 0];
}

/** Validate and normalise camera JSON (an object or a JSON string); throws with the reason,
 *  exactly the checks of Camera.from_json. */
export function cameraFromJSON(d) {
  if (typeof d === 'string') d = JSON.parse(d);
  if (!d || !Array.isArray(d.rotation) || !Array.isArray(d.center) || !Array.isArray(d.fov)
      || d.width === undefined || d.height === undefined) {
    throw new Error('camera JSON needs rotation[4], center[3], fov[2], width, height');
  }
  const rot = d.rotation.map(Number), cen = d.center.map(Number), fov = d.fov.map(Number);
  const w = Math.trunc(Number(d.width)), h = Math.trunc(Number(d.height));
  if (rot.length !== 4 || cen.length !== 3 || fov.length !== 2) {
    throw new Error('camera JSON: rotation must have 4 numbers, center 3, fov 2');
  }
  if (![...rot, ...cen, ...fov].every(Number.isFinite)) throw new Error('camera JSON: values must be finite');
  if (!fov.every((v) => v > 0 && v < Math.PI)) throw new Error('camera JSON: fov must be in (0, pi) radians');
  if (!(w >= 1 && h >= 1 && w <= 16384 && h <= 16384)) throw new Error('camera JSON: width and height must be in 1..16384');
  const n = Math.hypot(...rot);
  if (n === 0) throw new Error('zero quaternion');
  const off = d.principal_offset === undefined ? [0, 0] : d.principal_offset;
  if (!Array.isArray(off) || off.length !== 2 || !off.map(Number).every(Number.isFinite)) {
    throw new Error('camera JSON: principal_offset must be 2 finite numbers [dx, dy] (pixels)');
  }
  return makeCamera(rot.map((v) => v / n), cen, fov, w, h, off.map(Number));
}

export function cameraToJSON(cam) {
  return makeCamera(cam.rotation, cam.center, cam.fov, cam.width, cam.height, principalOffset(cam));
}

/** One row of a stream's cameras array (9 floats: quat wxyz, centre, fov x, fov y). */
export function fromStreamView(cam9, width, height, offset = 0) {
  const c = Array.from(cam9.slice(offset, offset + 9), Number);
  return makeCamera(c.slice(0, 4), c.slice(4, 7), [c[7], c[8]], width, height);
}

/** Camera at `eye` looking at `target`; `up` is the world direction shown up on screen. */
export function lookAt(eye, target, up = [0, 1, 0], fovY = 40 * DEG, width = 512, height = 512) {
  const z = normalize(sub(target, eye));
  const down = scale(up, -1);
  let x = cross(down, z); // screen right: x, y (down), z (forward) right-handed
  if (norm(x) < 1e-9) x = cross([0, 0, 1], z); // looking straight along up
  x = normalize(x);
  const y = cross(z, x);
  const r = [x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]]; // columns x, y, z
  const fovX = 2 * Math.atan(Math.tan(fovY / 2) * width / height);
  return makeCamera(matrixToQuat(r), eye, [fovX, fovY], width, height);
}

/** Orbit camera around `target` (y-up world): azimuth 0 looks from +z, 90 from +x,
 *  positive elevation from above. Degrees, as Camera.orbit. */
export function orbitCamera(azimuthDeg, elevationDeg, distance, target = [0, 0, 0],
  fovY = 40 * DEG, width = 512, height = 512) {
  const az = azimuthDeg * DEG, el = elevationDeg * DEG;
  const offset = scale([Math.sin(az) * Math.cos(el), Math.sin(el), Math.cos(az) * Math.cos(el)], distance);
  return lookAt(add(target, offset), target, [0, 1, 0], fovY, width, height);
}

/** Same pose; fov_y kept, fov_x follows the new aspect ratio; a principal offset scales
 *  with the focal length (Camera.resized). */
export function resized(cam, width, height) {
  const fovX = 2 * Math.atan(Math.tan(cam.fov[1] / 2) * width / height);
  const k = height / cam.height, [dx, dy] = principalOffset(cam);
  return makeCamera(cam.rotation, cam.center, [fovX, cam.fov[1]], width, height, [dx * k, dy * k]);
}

/** Camera-to-world rotation, row-major 9. */
export function camToWorld(cam) {
  return quatToMatrix(cam.rotation);
}

/** 4x4 world-to-camera (view) matrix, OpenCV axes, row-major 16 (Camera.world_to_cam). */
export function worldToCam(cam) {
  const r = quatToMatrix(cam.rotation);
  const c = cam.center;
  const v = new Array(16).fill(0);
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j < 3; j++) v[i * 4 + j] = r[j * 3 + i]; // R^T
    v[i * 4 + 3] = -(r[0 * 3 + i] * c[0] + r[1 * 3 + i] * c[1] + r[2 * 3 + i] * c[2]);
  }
  v[15] = 1;
  return v;
}

/** Focal lengths in pixels: f = size / (2 tan(fov / 2)). */
export function focal(cam) {
  return [cam.width / (2 * Math.tan(cam.fov[0] / 2)), cam.height / (2 * Math.tan(cam.fov[1] / 2))];
}

/** Everything the GPU projection needs, float64 numbers (the WGSL receives them as f32):
 *  view (row-major 3x4 world-to-camera), focal, tan(fov/2), size. */
export function projectionParams(cam) {
  const v = worldToCam(cam);
  const [fx, fy] = focal(cam);
  return {
    view: v.slice(0, 12), fx, fy,
    tanX: Math.tan(cam.fov[0] / 2), tanY: Math.tan(cam.fov[1] / 2),
    width: cam.width, height: cam.height, principalOffset: principalOffset(cam),
  };
}

/** Parse "orbit:AZ,EL,DIST" (degrees, degrees, world units) into orbit parameters, or null. */
export function parseOrbitSpec(spec) {
  const m = /^orbit:\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*,\s*([\d.]+)\s*$/.exec(String(spec));
  if (!m) return null;
  return { azimuth: Number(m[1]), elevation: Number(m[2]), distance: Number(m[3]) };
}

/** World-space point -> pixel (u, v) and depth z, the renderer's convention (pixel centres
 *  at integer + 0.5, u = fx x/z + W/2). For UI picking and tests. */
export function projectPoint(cam, p) {
  const v = worldToCam(cam);
  const x = v[0] * p[0] + v[1] * p[1] + v[2] * p[2] + v[3];
  const y = v[4] * p[0] + v[5] * p[1] + v[6] * p[2] + v[7];
  const z = v[8] * p[0] + v[9] * p[1] + v[10] * p[2] + v[11];
  const [fx, fy] = focal(cam);
  const [dx, dy] = principalOffset(cam);
  return [fx * x / z + cam.width / 2 + dx, fy * y / z + cam.height / 2 + dy, z];
}
