// Tele360 browser viewer: entry point, loaded by server/templates/viewer.html
// (/static/web/main.js). Plain ES modules, no build step. The viewer itself is the
// <tele360-player> element (web/player.js), here in its `page` mode.
//
// Modules:
//   web/transport/records.js   record parser (mirrors viewer_py/format/records.py)
//   web/transport/ws.js        WebSocket transport with reconnect + backoff (default)
//   web/transport/webrtc.js    WebRTC data channel transport + chunk reassembly (?transport=webrtc)
//   web/decode/core.js         WebCodecs decoding / server-decoded records -> complete frames
//   web/decode/decoder_worker.js, web/decode/decoder.js   the same, in a worker (default)
//   web/app/*                  the application (code map: docs/BROWSER.md): app.js wires
//                              config, session, gpu_session, render_loop, controls, overlay, api
//   web/gpu/pipeline.js        the WebGPU pipeline (reassembly, sort, splat)
//
// Controls, links, overlay, playback, stereo, quality: docs/BROWSER.md.
//
// URL parameters: stream=ID, transport=ws|webrtc, decoded=1 (server-decoded from the start),
// worker=0 (decode on the main thread), camera=orbit:AZ,EL[,DIST[,FOVY]] | view:I | camera
// JSON | b64:<base64url camera JSON> (kept up to date as the camera moves),
// bg=#rrggbb, present=canvas|readback (WebGPU canvas, or offscreen render + 2D canvas; the
// default is readback in headless Chromium, whose WebGPU canvas present loses the device),
// offer=PATH (WebRTC signaling endpoint, default /offer), scale=S, dpr=CAP, autoscale=0|1,
// budget_ms=MS, stereo=1|cross, baseline=B, info=1, autoorbit=1, orbit_speed=DEG_PER_S,
// rung=N (pin rung N of a bitrate ladder, 0 the best: /ws/ID?rung=N, /offer?rung=N).
//
// window.tele360 (for tests and people, e.g. from the console):
//   state            {frameIndex, framesShown, framesReceived, framesDropped, gaussians,
//                     mode: 'webcodecs'|'server-decoded', transport: 'ws'|'webrtc',
//                     connection, header, codec, message: {kind,title,text}|null, notices,
//                     held, fps, gaps, recordErrors, reconnects, present,
//                     latencyMs, latencyP95Ms (glass-to-glass p50/p95), behindMs, live,
//                     rung, rungs, rungPinned, rungSwitches, rungSwitch, reportsSent, ...}
//   capture(opts?)   Promise<PNG data URL>: renders offscreen (canvas size by default);
//                    opts: a camera (JSON or "orbit:..."/"view:I") or {camera, width, height,
//                    stereo, quilt} (?display=quilt: the quilt; quilt: false, one view)
//   setCamera(spec), getCamera()     camera JSON / "orbit:AZ,EL,DIST" / "view:I" / "default"
//   readbackCodes()  Promise: the GPU's reassembled integer codes of the frame on screen
//   waitForFrame(index?, {timeoutMs, hold})  Promise<{frameIndex, framesShown, gaussians}>:
//                    the next shown frame (no index) or the frame with that index; with
//                    hold: true the viewer keeps that frame on screen until release()
//   hold(), release()               freeze / unfreeze the frame on screen
//   saveSnapshot()   download capture() as a PNG (the 'Save snapshot' button)
//   stats            the overlay's numbers: {fps, frameIndex, framesShown, gaussians, drawn,
//                     stages: {receive, decode, reassemble, sort, draw, present} (ms),
//                     latencyMs, bitrateBps, transport, mode, dropped: {total, ...}, render, camera}
//   cameraInfo(), snapView(i), resetView(), setAutoOrbit(on), setStereo(mode|null, baseline),
//   eyeViews(camera?), setQuality({scale, dprCap, auto}), setInfo(on), link(), copyLink(),
//   recentreAt(clientX, clientY), playback(action, frame), refreshStreams(),
//   enterXR('immersive-vr' | 'immersive-ar') -> {ok, message} (web/xr.js)
//   timeStages(n), transportStats(), pipeline, app
//   debug            {orbitChains (auto-orbit ticks pending: 0 or 1), orbitTicks (run so far)}

// The page is one user of <tele360-player> (web/player.js): server/templates/viewer.html
// holds <tele360-player id="tele360" page controls>, which reads this page's settings.
import "./player.js";
