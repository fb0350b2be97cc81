// What the viewer tells the user: one blocking message (#tele360-message, kinds
// webgpu-missing, stream-missing, server-gone, failed, error) and non-blocking notices,
// mirrored in state.message and state.notices for tests (ui.js draws them).

export const MESSAGES = {
  webgpuMissing: {
    title: "WebGPU is not available in this browser",
    text: "The Tele360 viewer draws the performer with WebGPU. Open this page in a browser with WebGPU: " +
      "Chrome or Edge 113+ (Windows, macOS, ChromeOS, Android), Safari 26+, or Firefox 141+ on Windows. " +
      "On Linux, Chrome/Chromium needs the flags chrome://flags/#enable-unsafe-webgpu and #enable-vulkan " +
      "(or start it with --enable-unsafe-webgpu). The page must come from https:// or from localhost.",
  },
  noAdapter: {
    title: "WebGPU found no usable GPU",
    text: "navigator.gpu exists but no GPU adapter is available (the GPU or its driver may be blocklisted). " +
      "Update the graphics driver, or enable chrome://flags/#enable-unsafe-webgpu (Chrome/Chromium), then reload.",
  },
};

// A published recording's failures (web/transport/static_recording.js StaticError.why); the
// text is the error's, which names the URL and the problem.
export const STATIC_TITLES = {
  "no-range": "The host does not support Range requests",
  network: "The recording could not be fetched",
  http: "The host refused a request",
  truncated: "The recording file is cut short",
  damaged: "The recording file is damaged",
  mismatch: "The manifest does not match the recording",
  "no-decodable-rendition": "This recording cannot be shown in this browser", // (not 4406 "no-rendition": a live stream's ?codec=/?rung=)
};

export function errText(e) {
  return e && e.message ? e.message : String(e);
}

export class Messages {
  constructor(state, ui) {
    this.state = state;
    this.ui = ui;
  }

  /** Show the blocking message, or hide it (kind null). */
  show(kind, title, text) {
    this.state.message = kind ? { kind, title, text } : null;
    this.ui.showMessage(kind, title, text);
  }

  /** A message the viewer cannot get past by itself (also the status line and the console). */
  fatal(kind, title, text) {
    if (kind === "webgpu-missing") this.ui.setMode(null);
    this.show(kind, title, text);
    this.ui.setStatus(title);
    console.error(`tele360: ${title}: ${text}`);
  }

  /** Add or replace the notice of a kind; text null removes it. */
  notice(kind, text) {
    this.state.notices = this.state.notices.filter((n) => n.kind !== kind);
    if (text) this.state.notices.push({ kind, text });
    this.ui.notice(kind, text);
  }

  /** A transport state change (web/transport: retrying or failed, with its reason; the `why`
   *  of web/transport/reconnect.js CLOSE_CODES). */
  transport(s, info, stream, codecName) {
    if (s === "retrying") {
      const secs = (info.delayMs / 1000).toFixed(1);
      if (info.why === "stream-missing") {
        this.show("stream-missing", `Stream "${stream}" is not live`,
          `The server has no stream named "${stream}"${info.reason ? ` (${info.reason})` : ""}. ` +
          `Checking again every few seconds: the viewer starts by itself when the stream goes live.\n` +
          `Next check in ${secs} s. All streams: ${location.origin}/`);
      } else if (info.why === "busy") {
        this.show("server-gone", "The stream is full", `${info.reason || "Too many viewers."} Retrying in ${secs} s…`);
      } else if (info.why === "source-failed") {
        this.show("stream-missing", `Stream "${stream}" failed to start`, `${info.reason}\nRetrying in ${secs} s…`);
      } else {
        this.show("server-gone", "Connection to the server lost",
          `Retrying in ${secs} s (attempt ${info.attempt})…${info.reason ? ` [${info.code}: ${info.reason}]` : info.code ? ` [close code ${info.code}]` : ""}\n` +
          "The viewer resumes by itself when the server is back; the last picture stays on screen.");
      }
    } else if (s === "failed") {
      if (STATIC_TITLES[info.why]) {
        this.show("failed", STATIC_TITLES[info.why], info.reason || info.why);
      } else if (info.why === "no-server-decoder") {
        this.show("failed", "This stream cannot be shown in this browser",
          `Your browser cannot decode ${codecName} and this server has no server-side decoder (${info.reason}). ` +
          "Use a browser with a decoder for this codec, or ask for a VP9/AV1 stream.");
      } else if (info.why === "no-rendition") {
        // 4406: the ?codec= or the ?rung= of the page has no match; the server's reason names
        // the codecs or rungs the stream has
        this.show("failed", "The stream is not available in the codec or rung asked for",
          `${info.reason || `stream "${stream}" has no such rendition or rung`} (code ${info.code}). ` +
          "Open the page without ?codec= and ?rung= to let the viewer and the server choose, " +
          "or ask for a codec or rung the stream has.");
      } else {
        this.show("failed", "The server refused the connection", `${info.reason || info.why} (code ${info.code})`);
      }
    }
  }

  /** A header arrived: the connection works again, so "not live" / "lost" messages go. */
  streamBack() {
    const k = this.state.message && this.state.message.kind;
    if (k === "server-gone" || k === "stream-missing") this.show(null);
  }
}
