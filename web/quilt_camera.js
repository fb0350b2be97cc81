// Light-field quilts: N = C x R views of one frame tiled in one image (Looking Glass format,
// docs/VIEWER.md "Light-field quilts").
//
// ONE definition, MIRRORED in viewer_py/render/quilt.py: the same names (camelCase here),
// the same formulas, float64 both; tests/test_quilt_browser.py checks that they agree.
// Change both together. In short:
//  * order: view 0 = leftmost viewpoint, in the BOTTOM-left tile; view i in column i % C,
//    row i // C counted from the bottom (rows fill left to right, then upwards);
//  * a W x H quilt has tiles of floor(W / C) x floor(H / R) from the bottom-left corner;
//  * view i: theta_i = cone ((i + 0.5) / N - 0.5); the centre camera (at the tile size, fov_y
//    kept) slid by D tan(theta_i) along its right axis (D = the focus point's depth), the
//    same rotation (no toe-in), principal point moved by fx tan(theta_i) pixels (off-axis
//    frustum): the plane through the focus point has zero parallax.
import { cameraFromJSON, cameraToJSON, focal, makeCamera, principalOffset, quatToMatrix, resized } from './camera.js';

export const DEFAULT_CONE_DEG = 40;
export const MAX_VIEWS = 256;

/** "CxR" -> [cols, rows]; throws naming the accepted form. */
export function parseQuilt(text) {
  const m = /^\s*(\d+)\s*[xX]\s*(\d+)\s*$/.exec(String(text));
  if (!m) throw new Error(`bad quilt ${JSON.stringify(text)}: expected CxR, columns x rows of views (e.g. 8x6)`);
  const cols = Number(m[1]), rows = Number(m[2]);
  if (cols < 1 || rows < 1 || cols * rows < 2 || cols * rows > MAX_VIEWS) {
    throw new Error(`bad quilt ${JSON.stringify(text)}: needs 2..${MAX_VIEWS} views (columns x rows), got ${cols * rows}`);
  }
  return [cols, rows];
}

export function checkCone(coneDeg) {
  const c = Number(coneDeg);
  if (!(Number.isFinite(c) && c > 0 && c < 180)) throw new Error(`bad view cone ${JSON.stringify(coneDeg)}: expected degrees in (0, 180), e.g. 40`);
  return c;
}

/** theta_i in radians: cone ((i + 0.5) / n - 0.5). */
export function viewAngle(i, n, coneDeg) {
  return (coneDeg * Math.PI / 180) * ((i + 0.5) / n - 0.5);
}

/** {cols, rows, tileWidth, tileHeight, width, height, views, aspect} of a quilt of size
 *  [W, H], or of tile-sized views when size is null (quilt_layout). */
export function quiltLayout(cols, rows, size = null, tile = null) {
  let tw, th, w, h;
  if (size) {
    [w, h] = size.map(Math.trunc);
    tw = Math.floor(w / cols); th = Math.floor(h / rows);
    if (tw < 1 || th < 1) throw new Error(`quilt ${w}x${h} is too small for ${cols}x${rows} views`);
  } else {
    [tw, th] = tile.map(Math.trunc);
    w = cols * tw; h = rows * th;
  }
  return { cols, rows, tileWidth: tw, tileHeight: th, width: w, height: h, views: cols * rows, aspect: tw / th };
}

/** Top-left pixel [x, y] (image rows top to bottom) of view i's tile. */
export function tileOrigin(layout, i) {
  const col = i % layout.cols, row = Math.floor(i / layout.cols); // row counted from the bottom
  return [col * layout.tileWidth, layout.height - (row + 1) * layout.tileHeight];
}

/** D = (focus - c) . z, the focus point's depth in the centre camera; throws when <= 0. */
export function focalDistance(center, focus) {
  const r = quatToMatrix(center.rotation);
  const d = (focus[0] - center.center[0]) * r[2] + (focus[1] - center.center[1]) * r[5] + (focus[2] - center.center[2]) * r[8];
  if (!(Number.isFinite(d) && d > 1e-6)) {
    throw new Error(`the quilt's focus point [${focus.map((v) => Number(v).toFixed(4))}] is not in front of the camera: aim the camera at the performer (the orbit target)`);
  }
  return d;
}

/** The N = cols x rows view cameras (camera JSON), view 0 (leftmost) first. `center`
 *  (camera JSON) is resized to `tile` [w, h] first (fov_y kept) when given. */
export function quiltCameras(center, focus, cols, rows, coneDeg = DEFAULT_CONE_DEG, tile = null) {
  const cone = checkCone(coneDeg);
  let c = cameraFromJSON(center);
  if (tile && (tile[0] !== c.width || tile[1] !== c.height)) c = resized(c, tile[0], tile[1]);
  const d = focalDistance(c, focus);
  const r = quatToMatrix(c.rotation);
  const xAxis = [r[0], r[3], r[6]];
  const [fx] = focal(c);
  const [bx, by] = principalOffset(c);
  const n = cols * rows;
  const out = [];
  for (let i = 0; i < n; i++) {
    const t = Math.tan(viewAngle(i, n, cone));
    const ctr = c.center.map((v, k) => v + (d * t) * xAxis[k]);
    out.push(cameraToJSON(makeCamera(c.rotation, ctr, c.fov, c.width, c.height, [bx + fx * t, by])));
  }
  return out;
}
