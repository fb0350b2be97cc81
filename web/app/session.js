// The stream session: the transport (WebSocket, or WebRTC with ?transport=webrtc) feeding
// the decoder (web/decode, in a worker by default), and the choice of who decodes: the
// browser's WebCodecs, or the server ("server-decoded" records) when asked for or when the
// browser cannot decode the codec (the decoder's "fallback" message). A published recording
// (config.manifest, docs/PUBLISH.md) plays from a static host instead: the manifest, the
// rendition this browser decodes (the live page's rule), records by HTTP Range
// (web/transport/static_recording.js); there is no server to decode for it.

import { WsTransport, wsUrl } from "../transport/ws.js";
import { WebRTCTransport } from "../transport/webrtc.js";
import { createDecoder } from "../decode/decoder.js";
import { firstDecodable } from "../decode/renditions.js";
import { StaticRecording, loadManifest, streamsOfRung } from "../transport/static_recording.js";

// A recording is not live: frames may queue in the decoder (a seek hands out a whole GOP at
// once) without being dropped as late.
const STATIC_DECODER_OPTIONS = { maxLagMs: 60000 };

/** Who decodes at start: {mode: "webcodecs" | "server-decoded", reason}. The decoder
 * switches to server-decoded later by itself when WebCodecs cannot decode the stream. */
export function chooseDecoding(config) {
  return config.decoded
    ? { mode: "server-decoded", reason: "requested with ?decoded=1" }
    : { mode: "webcodecs", reason: "" };
}

/** An audio record (kind 0x41, docs/FORMAT.md 5.4), by its envelope's kind byte. */
export function isAudioRecord(buf) {
  const u8 = buf instanceof Uint8Array ? buf : new Uint8Array(buf);
  return u8.length > 4 && u8[4] === 0x41;
}

export class StreamSession {
  /** onRecord(buf): each record as it arrives (before it moves to the worker);
   * onDecoderMessage(m): web/decode's messages; onConnection(): the connection changed. */
  constructor({ config, state, ui, messages, onRecord, onDecoderMessage, onConnection, onPlayback = () => {}, onAudio = null, onAudioTrack = null }) {
    this.config = config;
    this.onAudio = onAudio; // audio records go here (web/app/audio.js), not to the picture decoder
    this.onAudioTrack = onAudioTrack; // a WebRTC audio track (the sound over RTP) goes here
    this.state = state;
    this.ui = ui;
    this.messages = messages;
    this.onRecord = onRecord;
    this.onDecoderMessage = onDecoderMessage;
    this.onConnection = onConnection;
    this.onPlayback = onPlayback;
    this.decoder = null;
    this.transport = null;
  }

  start() {
    if (this.config.manifest) return this.startStatic();
    this.decoder = createDecoder({
      useWorker: this.config.worker,
      onMessage: (m) => (m.type === "fallback" ? this.switchToServerDecoded(m.reason, m.detail) : this.onDecoderMessage(m)),
    });
    this.state.decodeIn = this.decoder.where;
    this.transport = this.makeTransport();
    this.transport.start();
    return Promise.resolve();
  }

  /** A published recording: the manifest, a rendition this browser decodes, then its GOPs. */
  async startStatic() {
    const cfg = this.config;
    const url = new URL(cfg.manifest, location.href).href;
    this.state.transport = "static";
    this.state.connection = "connecting";
    let manifest;
    try {
      manifest = await loadManifest(url);
    } catch (e) {
      this.onTransportState("failed", { why: e.why || "error", url, reason: e.message, code: 0 });
      console.error(`tele360: ${url}: ${e.why || "error"}: ${e.message}`);
      return;
    }
    this.state.manifest = { url, frames: manifest.frames, fps: manifest.fps, codecs: manifest.codecs, layout: manifest.layout };
    const streams = streamsOfRung(manifest, cfg.rung ?? 0);
    const forced = cfg.codec ? streams.filter((s) => s.codec === cfg.codec) : [];
    const { rendition, refused } = forced.length ? { rendition: forced[0], refused: [] }
      : await firstDecodable(streams.map((s) => ({ ...s, views: manifest.views, tile_width: manifest.tile_width, tile_height: manifest.tile_height })));
    if (!rendition) {
      const text = `This browser decodes none of the recording's renditions (${refused.join("; ")}), and a static host has no ` +
        "server to decode for it. Publish a VP9 rendition too (tele360 encode --codec hevc,vp9), or use a browser with a decoder.";
      this.onTransportState("failed", { why: "no-decodable-rendition", url, reason: text, code: 0 });
      console.error(`tele360: ${url}: no-decodable-rendition: ${text}`);
      return;
    }
    this.state.rendition = rendition.codec;
    const stream = manifest.streams.find((s) => s.url === rendition.url);
    this.decoder = createDecoder({
      useWorker: cfg.worker, options: STATIC_DECODER_OPTIONS,
      onMessage: (m) => (m.type === "fallback"
        ? this.messages.show("failed", "This recording cannot be decoded here", `${m.detail} (${stream.url}); a static host has no server to decode for it.`)
        : this.onDecoderMessage(m)),
    });
    this.state.decodeIn = this.decoder.where;
    this.transport = new StaticRecording({
      manifestUrl: url, manifest, stream,
      onRecord: (buf) => { this.onRecord(buf); this.decoder.push(buf); },
      onAudio: this.onAudio,
      onState: (s, info) => this.onTransportState(s, info),
      onPlayback: (st) => this.onPlayback(st),
      autoplay: cfg.autoplay !== false, loop: cfg.loop !== false, rate: cfg.rate ?? 1,
    });
    this.transport.onGap = (reason) => this.decoder.gap(reason);
    this.onPlayback(this.transport.playbackState());
    this.transport.start();
  }

  makeTransport() {
    const cfg = this.config;
    const onRecord = (buf) => {
      this.onRecord(buf);
      if (this.onAudio && isAudioRecord(buf)) this.onAudio(buf);
      else this.decoder.push(buf);
    };
    const onState = (s, info) => this.onTransportState(s, info);
    if (cfg.transport === "webrtc" && !cfg.webrtc_available) {
      this.messages.notice("transport", "This server offers no WebRTC (its signaling endpoint is off): using the WebSocket instead.");
      cfg.transport = "ws";
      this.state.transport = "ws";
    }
    const decoded = this.state.mode === "server-decoded";
    if (cfg.transport === "webrtc") {
      // the sound as an RTP track unless ?webrtc_audio=records (docs/AUDIO.md "WebRTC viewers")
      const onTrack = this.onAudioTrack && cfg.webrtcAudio !== "records" ? this.onAudioTrack : null;
      return new WebRTCTransport({ offerUrl: cfg.webrtc_offer, stream: cfg.stream, codec: this.state.rendition, decoded, onRecord, onState, onTrack });
    }
    // on an edge server the page lists the other edges: the transport fails over along them
    return new WsTransport({ url: wsUrl(decoded ? cfg.ws_decoded : cfg.ws), onRecord, onState, alternates: cfg.edges || [] });
  }

  /** A frame went on screen (the static transport's clock starts with the first). */
  frameShown() {
    const t = this.transport;
    if (t && t.kind === "static") t.firstShown();
  }

  onTransportState(s, info) {
    this.state.connection = s;
    if (s === "retrying") {
      this.state.reconnects++;
      this.decoder.gap(`transport ${info.why}`);
    }
    this.messages.transport(s, info, this.config.stream, this.codecName());
    this.onConnection();
  }

  /** The viewer's report (web/app/report.js) to the server, over the WebSocket or the
   * WebRTC data channel (server/viewing.py reads both); true when it went out. */
  sendReport(text) {
    const t = this.transport;
    return !!(t && typeof t.sendText === "function" && t.sendText(text));
  }

  codecName() {
    const h = this.state.header;
    return h ? `${h.codec.toUpperCase()} (${(h.codec_strings && h.codec_strings.msb) || "?"})` : "this codec";
  }

  /** The browser cannot decode the stream (reason "codec-missing", or its decoder failed):
   * ask the server for decoded records instead, and say so. */
  switchToServerDecoded(reason, detail) {
    if (this.state.mode === "server-decoded") {
      this.messages.show("error", "Decoding failed", `${detail}`);
      return;
    }
    this.state.mode = "server-decoded";
    this.state.modeReason = detail;
    const h = this.state.header;
    const what = reason === "codec-missing" ? `${detail}.` : `The browser's video decoder failed (${detail}).`;
    const text = `${what} Switched to server-decoded mode: the server decodes ${h ? h.codec.toUpperCase() : "the video"} ` +
      "and sends the decoded Gaussians (more bandwidth, same picture).";
    this.messages.notice("codec-missing", text);
    this.ui.setMode("server-decoded", detail);
    console.warn("tele360:", text);
    this.decoder.gap("switching to server-decoded mode");
    if (this.transport.kind === "webrtc") this.transport.setDecoded(true);
    else this.transport.setUrl(wsUrl(this.config.ws_decoded));
  }

  close() {
    if (this.transport) this.transport.close();
    if (this.decoder) this.decoder.close();
  }
}
