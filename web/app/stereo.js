// Side-by-side stereo (docs/BROWSER.md "Stereo"): null (off), "parallel" (left eye on the
// left) or "cross" (cross-eyed: right eye on the left).

import { cameraFromJSON, cameraToJSON, makeCamera, quatToMatrix, resized } from "../camera.js";

/** "parallel" | "cross" | null from what a caller gives (true means parallel). */
export function stereoMode(mode) {
  if (mode === true) return "parallel";
  return mode === "parallel" || mode === "cross" ? mode : null;
}

/** The two eye cameras for a centre camera (JSON): each half as wide, fov_y kept, centres
 * +-baseline/2 along the camera's x axis (parallel axes). [{camera, x, width, eye}] in
 * screen order. */
export function eyeViews(center, baseline, mode = "parallel") {
  const c = cameraFromJSON(center);
  const W = c.width, H = c.height;
  const wl = Math.max(1, Math.floor(W / 2)), wr = Math.max(1, W - wl);
  const r = quatToMatrix(c.rotation);
  const xAxis = [r[0], r[3], r[6]];
  const eye = (sign, w) => {
    const half = resized(c, w, H);
    const ctr = c.center.map((v, i) => v + sign * (baseline / 2) * xAxis[i]);
    return cameraToJSON(makeCamera(half.rotation, ctr, half.fov, w, H));
  };
  const left = eye(-1, wl), right = eye(+1, wr);
  return mode === "cross"
    ? [{ camera: right, x: 0, width: wl, eye: "right" }, { camera: left, x: wl, width: wr, eye: "left" }]
    : [{ camera: left, x: 0, width: wl, eye: "left" }, { camera: right, x: wl, width: wr, eye: "right" }];
}

/** The eye under canvas column u: {camera, u (in that eye)}. */
export function eyeAt(eyes, u) {
  const e = eyes.find((x) => u >= x.x && u < x.x + x.width) || eyes[0];
  return { camera: e.camera, u: u - e.x };
}

/** Both eyes rendered offscreen and put side by side, as on screen: RGBA of cam's size. */
export async function captureEyes(pipeline, cam, baseline, mode) {
  const rgba = new Uint8ClampedArray(cam.width * cam.height * 4);
  for (const e of eyeViews(cam, baseline, mode)) {
    const px = await pipeline.capturePixels(e.camera, e.width, cam.height);
    for (let y = 0; y < cam.height; y++) rgba.set(px.rgba.subarray(y * e.width * 4, (y + 1) * e.width * 4), (y * cam.width + e.x) * 4);
  }
  return rgba;
}
