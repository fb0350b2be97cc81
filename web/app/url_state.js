// Camera state in the page URL (docs/BROWSER.md "Links"):
//
//   ?camera=view:I | orbit:AZ,EL[,DIST[,FOVY]] | <camera JSON, URL-encoded> | b64:<base64url JSON>
//
// The camera JSON is the headless viewer's camera file (docs/FORMAT.md section 8,
// `tele360 snapshot --camera FILE.json`): {"rotation": [w,x,y,z], "center": [x,y,z],
// "fov": [fx, fy], "width": W, "height": H}, at the canvas's render size. As the camera
// moves the page rewrites its own URL (history.replaceState, at most every THROTTLE_MS,
// the last move always written): `view:I` while a stream view is shown, else the JSON.

export const THROTTLE_MS = 250;

function b64urlDecode(s) {
  let t = s.replace(/-/g, "+").replace(/_/g, "/");
  while (t.length % 4) t += "=";
  const bin = atob(t);
  const bytes = Uint8Array.from(bin, (c) => c.charCodeAt(0));
  return new TextDecoder().decode(bytes);
}

export function b64urlEncode(text) {
  const bytes = new TextEncoder().encode(text);
  let bin = "";
  for (const b of bytes) bin += String.fromCharCode(b);
  return btoa(bin).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

/** A ?camera= value (already URL-decoded) -> a spec for CameraControl.set (string or JSON object). */
export function parseCameraParam(value) {
  if (value === null || value === undefined) return null;
  const s = String(value).trim();
  if (!s) return null;
  if (/^(orbit|view):/.test(s) || s === "default") return s;
  if (s.startsWith("{")) return JSON.parse(s);
  const b = s.startsWith("b64:") ? s.slice(4) : s;
  if (/^[A-Za-z0-9_-]+={0,2}$/.test(b)) {
    let text;
    try {
      text = b64urlDecode(b);
    } catch (e) {
      throw new Error(`camera: not base64url JSON (${e.message})`);
    }
    return JSON.parse(text);
  }
  throw new Error(`camera: use view:I, orbit:AZ,EL[,DIST[,FOVY]], a camera JSON or b64:<base64url JSON>; got ${s.slice(0, 40)}`);
}

/** Encode a query value, keeping the characters of JSON that need no escaping in a query
 * readable (, : [ ]). */
export function encodeQueryValue(v) {
  return encodeURIComponent(v).replace(/%2C/gi, ",").replace(/%3A/gi, ":").replace(/%5B/gi, "[").replace(/%5D/gi, "]");
}

/** `search` with `key` set to the raw `value` (encoded here) or removed (null). */
export function withParam(search, key, value) {
  const parts = (search.startsWith("?") ? search.slice(1) : search).split("&").filter((p) => p && decodeURIComponent(p.split("=")[0]) !== key);
  if (value !== null && value !== undefined) parts.push(`${encodeURIComponent(key)}=${encodeQueryValue(value)}`);
  return parts.length ? `?${parts.join("&")}` : "";
}

/** The ?camera= value for the camera on screen. */
export function cameraParam(control, cameraJson) {
  if (control.kind === "view") return `view:${control.viewIndex}`;
  if (!cameraJson) return null;
  return JSON.stringify({ rotation: cameraJson.rotation, center: cameraJson.center, fov: cameraJson.fov,
    width: cameraJson.width, height: cameraJson.height });
}

/** Throttled history.replaceState of ?camera=. */
export class UrlSync {
  constructor(getValue, { throttleMs = THROTTLE_MS } = {}) {
    this.getValue = getValue;
    this.throttleMs = throttleMs;
    this.timer = null;
    this.lastWrite = 0;
    this.writes = 0;
    this.enabled = typeof history !== "undefined" && typeof history.replaceState === "function";
  }

  /** The camera changed: write it now or at the end of the throttle window. */
  changed() {
    if (!this.enabled || this.timer) return;
    const wait = Math.max(0, this.lastWrite + this.throttleMs - performance.now());
    this.timer = setTimeout(() => {
      this.timer = null;
      this.flush();
    }, wait);
  }

  flush() {
    clearTimeout(this.timer);
    this.timer = null;
    const v = this.getValue();
    const search = withParam(location.search, "camera", v);
    if (search !== location.search) {
      try {
        history.replaceState(history.state, "", `${location.pathname}${search}${location.hash}`);
        this.writes++;
      } catch (_) { /* some embedders refuse replaceState */ }
    }
    this.lastWrite = performance.now();
  }
}
