// The page's settings (docs/BROWSER.md "URL parameters"): the template's #tele360-config
// JSON (server/routers/pages.py viewer_config), window.TELE360_CONFIG for embedders,
// data-stream on #tele360, the /view/{stream} path, then URL parameters, later ones winning.

import { withQueryParam } from "../transport/ws.js";

export const DEFAULT_BASELINE = 0.064; // world units (metres for the performer): an adult's eye distance

function truthy(v) {
  return v !== null && v !== undefined && ["1", "true", "yes", "on"].includes(String(v).toLowerCase());
}

function num(v) {
  if (v === null || v === undefined || v === "") return null;
  const x = Number(v);
  return Number.isFinite(x) ? x : null;
}

/** [r, g, b] in [0, 1] from [r, g, b], "#rrggbb" or "r,g,b" (0..1 or 0..255); black otherwise. */
export function parseBackground(v) {
  if (Array.isArray(v) && v.length >= 3) return v.slice(0, 3).map(Number);
  if (typeof v === "string") {
    const m = /^#?([0-9a-f]{6})$/i.exec(v.trim());
    if (m) return [0, 2, 4].map((i) => parseInt(m[1].slice(i, i + 2), 16) / 255);
    const parts = v.split(",").map(Number);
    if (parts.length === 3 && parts.every((x) => Number.isFinite(x))) return parts.map((x) => (x > 1 ? x / 255 : x));
  }
  return [0, 0, 0];
}

/** `value` (the page's `?offer=`) as a URL on this page's origin, or the reason it is refused:
 *  the offer carries the page's ICE candidates (its addresses), so a link must not be able
 *  to send it to another site. {url, error}, one of them null. */
export function sameOriginUrl(value, base = location.href) {
  let u;
  try {
    u = new URL(value, base);
  } catch (_) {
    return { url: null, error: `Ignoring ?offer=${String(value).slice(0, 80)}: not a URL.` };
  }
  const origin = new URL(base).origin;
  if (u.origin !== origin) {
    return { url: null, error: `Ignoring ?offer=${String(value).slice(0, 80)}: WebRTC offers go only to this ` +
      `page's server (${origin}), never to another site. Using the server's own /offer.` };
  }
  return { url: u.pathname + u.search, error: null };
}

/** The page's settings; `element`: the settings of one <tele360-player> (web/player.js)
 * instead, which reads neither the page's config nor its URL (they belong to the page). */
export function readConfig(element = null) {
  let cfg = {};
  const node = element ? null : document.getElementById("tele360-config");
  if (node) {
    try {
      cfg = JSON.parse(node.textContent || "{}") || {};
    } catch (e) {
      console.warn("tele360: #tele360-config is not JSON:", e);
    }
  }
  if (element) cfg = { ...element, embedded: true };
  else if (typeof window.TELE360_CONFIG === "object" && window.TELE360_CONFIG) cfg = { ...cfg, ...window.TELE360_CONFIG };
  const p = new URLSearchParams(element ? "" : location.search);
  const root = element ? null : document.getElementById("tele360");
  let stream = p.get("stream") || cfg.stream || (root && root.dataset.stream) || "";
  if (!stream) {
    const m = /\/view\/([^/?#]+)/.exec(location.pathname);
    stream = m ? decodeURIComponent(m[1]) : "demo";
  }
  const enc = encodeURIComponent(stream);
  const offer = p.get("offer") === null ? { url: null, error: null } : sameOriginUrl(p.get("offer"));
  const sameStream = cfg.stream === stream;
  // ?rung=N pins rung N of a bitrate ladder (0 the best) on the coded records' URLs (server
  // decoding reads the primary, whatever the rung)
  const rung = p.get("rung") ?? (cfg.rung !== undefined && cfg.rung !== null ? String(cfg.rung) : null);
  const pin = (url) => (rung === null || rung === "" ? url : withQueryParam(url, "rung", rung));
  return {
    ...cfg,
    stream,
    rung: rung === null || rung === "" ? null : (Number.isInteger(Number(rung)) ? Number(rung) : rung),
    ws: pin(sameStream && cfg.ws ? cfg.ws : `/ws/${enc}`),
    ws_decoded: sameStream && cfg.ws_decoded ? cfg.ws_decoded : `/ws/${enc}?decoded=1`,
    // server/routers/webrtc.py: POST /offer with the stream id in the body; the page's
    // config says null when the server has no WebRTC
    // (?offer= only names a path of this server: sameOriginUrl)
    webrtc_offer: pin(offer.url || cfg.webrtc_offer || "/offer"),
    webrtc_available: !!offer.url || cfg.webrtc_offer !== null,
    offerRefused: offer.error,
    transport: (p.get("transport") || cfg.transport || "ws").toLowerCase() === "webrtc" ? "webrtc" : "ws",
    // over WebRTC the sound comes as an RTP track, or with "records" as audio records on the data channel
    webrtcAudio: (p.get("webrtc_audio") || cfg.webrtc_audio || "track") === "records" ? "records" : "track",
    decoded: truthy(p.get("decoded")) || cfg.decoded === true,
    worker: p.get("worker") === null ? cfg.worker !== false : truthy(p.get("worker")),
    camera: p.get("camera") || cfg.camera || null,
    background: parseBackground(p.get("bg") || cfg.background),
    present: ["canvas", "readback"].includes(p.get("present")) ? p.get("present") : cfg.present || null,
    scale: num(p.get("scale")),
    dpr: num(p.get("dpr")),
    autoscale: p.get("autoscale") === null ? null : truthy(p.get("autoscale")),
    stereo: p.get("stereo") === null ? null : (p.get("stereo") === "cross" ? "cross" : truthy(p.get("stereo")) ? "parallel" : null),
    baseline: num(p.get("baseline")),
    info: truthy(p.get("info")),
    autoOrbit: truthy(p.get("autoorbit")),
    orbitSpeed: num(p.get("orbit_speed")) ?? 20,
    frameBudgetMs: num(p.get("budget_ms")),
    // a published recording (docs/PUBLISH.md): its manifest.json, from the page's config or
    // the <tele360-player> element only (never from the URL: a link must not point a page at
    // another site's data); playback settings the element's attributes also set
    manifest: cfg.manifest || null,
    autoplay: cfg.autoplay !== false,
    loop: cfg.loop !== false,
    rate: num(p.get("rate")) ?? num(cfg.rate) ?? 1,
    codec: p.get("codec") || cfg.codec || null,
  };
}
