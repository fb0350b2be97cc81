// The HUD status line and the overlay of numbers ('i'; docs/BROWSER.md "Overlay"), both
// from one stats object (window.tele360.stats; the stages are stats.js's).

import { behindLive } from "./stats.js";

/** The overlay's numbers. app: the ViewerApp (state, frame stats, pipeline, canvas...). */
export function computeStats(app) {
  const s = app.state;
  const f = app.frameStats.snapshot();
  const d = app.decoderStats || {};
  const pst = (app.gpu.pipeline && app.gpu.pipeline.stats) || {};
  const dropped = {
    replaced: s.framesDropped, // decoded but replaced by a newer one before it was drawn
    decoderBehind: d.droppedBehind || 0, // dropped by the decoder to catch up (to the next keyframe)
    incomplete: d.incompleteDropped || 0, // one half of the frame never came out
    present: pst.dropped || 0, // read-back present still busy
  };
  dropped.total = dropped.replaced + dropped.decoderBehind + dropped.incomplete;
  const shown = app.renderLoop.current; // the meta of the frame on screen
  const fps = (s.header && s.header.fps) || 30;
  const { behindMs, live } = shown ? behindLive(shown.timestamp, fps) : { behindMs: null, live: false };
  return {
    fps: Math.round(app.renderLoop.fps.fps() * 10) / 10,
    frameIndex: s.frameIndex,
    framesShown: s.framesShown,
    framesReceived: s.framesReceived,
    gaussians: s.gaussians,
    drawn: pst.drawn ?? 0,
    stages: f.stages,
    latencyMs: f.latencyMs,
    glassToGlass: f.glassToGlass, // {p50, p95, samples, late, frames}: capture -> presented
    behindMs,
    live,
    rung: s.rung,
    rungs: s.rungs,
    gpuFrameMs: f.gpuFrameMs,
    bitrateBps: f.bitrateBps,
    bytesReceived: f.bytesReceived,
    transport: s.transport,
    connection: s.connection,
    mode: s.mode,
    decodeIn: s.decodeIn,
    codec: s.codec,
    dropped,
    render: { width: app.canvas.width, height: app.canvas.height, scale: app.quality.scale, dprCap: app.quality.dprCap,
      auto: app.quality.auto, stereo: app.stereo.mode, present: app.gpu.present },
    camera: app.cam.describe(),
    playback: s.playback ? s.playback.state : null,
    last: f.last,
  };
}

const modeText = (mode, decodeIn) => (mode === "server-decoded" ? "server-decoded" : `WebCodecs (${decodeIn})`);

/** The HUD's status line: connection, stream, codec and layout, decoder, Gaussians, fps. */
export function statusLine(state, st) {
  const h = state.header;
  const parts = [`${state.transport === "webrtc" ? "WebRTC" : "WebSocket"} ${state.connection}`, `"${state.stream}"`];
  if (h) parts.push(`${h.codec.toUpperCase()} ${h.views}×${h.tile_width}×${h.tile_height}`);
  parts.push(modeText(state.mode, state.decodeIn));
  if (state.gaussians) parts.push(`${state.gaussians.toLocaleString("en-US")} Gaussians`);
  parts.push(`${st.fps.toFixed(1)} fps`);
  const live = liveText(state, st);
  if (live) parts.push(live);
  const rung = rungText(st.rung, st.rungs);
  if (rung) parts.push(rung);
  const g = st.glassToGlass;
  if (g && g.p50 !== null) parts.push(`latency ${Math.round(g.p50)} ms (p95 ${Math.round(g.p95)})`);
  if (state.avOffsetMs !== null && state.avOffsetMs !== undefined) parts.push(`A/V ${avText(state.avOffsetMs)}`);
  if (state.held) parts.push("held");
  return parts.join(" · ");
}

/** An A/V offset as the HUD shows it: "+12 ms" (picture after its sound), "-8 ms" (before). */
export function avText(ms) {
  return `${ms > 0 ? "+" : ""}${Math.round(ms)} ms`;
}

/** "live", "behind by N ms", or nothing (no frame yet, a paused or held picture). */
export function liveText(state, st) {
  if (st.behindMs === null || state.held || (state.playback && state.playback.state !== "playing")) return "";
  return st.live ? "live" : `behind by ${st.behindMs.toLocaleString("en-US")} ms`;
}

/** "rung R of N" (R numbered as ?rung= and the server number them: 0 is the best), or
 * nothing for a stream without a ladder. */
export function rungText(rung, rungs) {
  if (rung === null || rung === undefined || !rungs) return "";
  return `rung ${rung} of ${rungs}${rung === 0 ? " (best)" : rung === rungs - 1 ? " (lowest)" : ""}`;
}

/** The overlay's rows: [[field, label, text]...] (ui.js setInfo). */
export function infoRows(st) {
  const ms = (v) => (v === null || v === undefined ? "–" : `${v < 10 ? v.toFixed(1) : Math.round(v)} ms`);
  const g = st.stages;
  const rate = st.bitrateBps >= 1e6 ? `${(st.bitrateBps / 1e6).toFixed(1)} Mbit/s` : `${Math.round(st.bitrateBps / 1e3)} kbit/s`;
  const r = st.render;
  return [
    ["fps", "fps", st.fps.toFixed(1)],
    ["frame", "frame", `${st.frameIndex < 0 ? "–" : st.frameIndex}${st.playback ? ` (${st.playback})` : ""} · shown ${st.framesShown}`],
    ["stages", "receive / decode / reassemble", `${ms(g.receive)} / ${ms(g.decode)} / ${ms(g.reassemble)}`],
    ["gpu", "sort / draw", `${ms(g.sort)} / ${ms(g.draw)}${g.present ? ` (+ present ${ms(g.present)})` : ""}`],
    ["latency", "glass-to-glass p50 / p95", `${ms(st.glassToGlass.p50)} / ${ms(st.glassToGlass.p95)}` +
      ` · to drawn ${ms(st.latencyMs)} · behind ${st.behindMs === null ? "–" : `${st.behindMs} ms`}`],
    ["rung", "rung", rungText(st.rung, st.rungs) || "no ladder"],
    ["gaussians", "Gaussians", `${st.gaussians.toLocaleString("en-US")} (drawn ${st.drawn.toLocaleString("en-US")})`],
    ["bitrate", "received", rate],
    ["transport", "transport / decoder", `${st.transport === "webrtc" ? "WebRTC" : "WebSocket"} (${st.connection}) / ${modeText(st.mode, st.decodeIn)}`],
    ["dropped", "dropped", `${st.dropped.total}${st.dropped.present ? ` (+${st.dropped.present} not presented)` : ""}`],
    ["render", "render", `${r.width}×${r.height} · scale ${Math.round(r.scale * 100)}%${r.auto ? " auto" : ""} · dpr ≤ ${r.dprCap}${r.stereo ? ` · stereo ${r.stereo}` : ""}`],
    ["camera", "camera", st.camera],
  ];
}
