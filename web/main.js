// Tele360 browser viewer: entry point, loaded by server/templates/viewer.html
// (/static/web/main.js). Plain ES modules, no build step.
//
// Modules:
//   web/transport/records.js   record parser (mirrors viewer_py/format/records.py)
//   web/transport/ws.js        WebSocket transport with reconnect + backoff (default)
//   web/transport/webrtc.js    WebRTC data channel transport + chunk reassembly (?transport=webrtc)
//   web/decode/core.js         WebCodecs decoding / server-decoded records -> complete frames
//   web/decode/decoder_worker.js, web/decode/decoder.js   the same, in a worker (default)
//   web/app/app.js             the application: wiring, rendering, messages, window.tele360
//   web/app/ui.js              DOM (ids listed there), web/app/camera_control.js  camera
//   web/gpu/pipeline.js        the WebGPU pipeline (reassembly, sort, splat)
//
// URL parameters: stream=ID, transport=ws|webrtc, decoded=1 (server-decoded from the start),
// worker=0 (decode on the main thread), camera=orbit:AZ,EL,DIST | view:I | camera JSON,
// bg=#rrggbb, present=canvas|readback (WebGPU canvas, or offscreen render + 2D canvas; the
// default is readback in headless Chromium, whose WebGPU canvas present loses the device),
// offer=PATH (WebRTC signaling endpoint, default /offer).
//
// window.tele360 (for tests and people, e.g. from the console):
//   state            {frameIndex, framesShown, framesReceived, framesDropped, gaussians,
//                     mode: 'webcodecs'|'server-decoded', transport: 'ws'|'webrtc',
//                     connection, header, codec, message: {kind,title,text}|null, notices,
//                     held, fps, gaps, recordErrors, reconnects, present, ...}
//   capture(opts?)   Promise<PNG data URL>: renders offscreen (canvas size by default);
//                    opts: a camera (JSON or "orbit:..."/"view:I") or {camera, width, height}
//   setCamera(spec), getCamera()     camera JSON / "orbit:AZ,EL,DIST" / "view:I" / "default"
//   readbackCodes()  Promise: the GPU's reassembled integer codes of the frame on screen
//   waitForFrame(index?, {timeoutMs, hold})  Promise<{frameIndex, framesShown, gaussians}>:
//                    the next shown frame (no index) or the frame with that index; with
//                    hold: true the viewer keeps that frame on screen until release()
//   hold(), release()               freeze / unfreeze the frame on screen
//   saveSnapshot()   download capture() as a PNG (the 'Save snapshot' button)
//   timeStages(n), transportStats(), pipeline, app

import { ViewerApp, readConfig } from "./app/app.js";
import { ViewerUI } from "./app/ui.js";

function loadStyle() {
  if (document.querySelector("link[data-tele360-style]")) return;
  const link = document.createElement("link");
  link.rel = "stylesheet";
  link.href = new URL("./style.css", import.meta.url).toString();
  link.dataset.tele360Style = "";
  document.head.appendChild(link);
}

async function main() {
  loadStyle();
  const config = readConfig();
  const ui = new ViewerUI(document.getElementById("tele360"));
  const app = new ViewerApp(config, ui);
  window.tele360 = app.api();
  try {
    await app.start();
  } catch (e) {
    app.fatal("error", "The viewer failed to start", e && e.message ? e.message : String(e));
  }
}

if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", main, { once: true });
else main();
