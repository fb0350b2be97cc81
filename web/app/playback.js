// Playback of recording-backed streams (docs/SERVER.md "Playback": POST to the page config's
// `control` URL with {action: play | pause | step | seek, frame}). The viewer page's `control`
// is its own session's (/api/streams/{id}/sessions/{session}/control): a pause here pauses
// only this viewer. The shared playback (every viewer without a session) needs a token.

export const POLL_MS = 1000;

export class PlaybackClient {
  /** url: the control endpoint (the page config's `control`); onState(state) after every
   * answer: {state: playing | paused | ended, frame_index, frame_count, first_frame,
   * last_frame, fps, ...}; onError(message). */
  constructor(url, { onState = () => {}, onError = () => {}, initial = null } = {}) {
    this.url = url;
    this.onState = onState;
    this.onError = onError;
    this.state = initial;
    this.timer = null;
    this.busy = false;
    this.requests = 0;
  }

  async request(method, body) {
    this.requests++;
    const r = await fetch(this.url, {
      method, headers: body ? { "Content-Type": "application/json" } : {}, body: body ? JSON.stringify(body) : undefined,
      cache: "no-store",
    });
    let data = null;
    try {
      data = await r.json();
    } catch (_) { /* not JSON */ }
    if (!r.ok) throw new Error((data && data.detail) || `HTTP ${r.status}`);
    this.state = data;
    this.onState(data);
    return data;
  }

  send(action, frame) {
    const body = frame === undefined || frame === null ? { action } : { action, frame: Math.trunc(frame) };
    return this.request("POST", body).catch((e) => {
      this.onError(`playback ${action} failed: ${e.message}`);
      throw e;
    });
  }

  play() { return this.send("play"); }
  pause() { return this.send("pause"); }
  step() { return this.send("step"); }
  seek(frame) { return this.send("seek", frame); }

  toggle() {
    return this.state && this.state.state === "playing" ? this.pause() : this.play();
  }

  refresh() {
    if (this.busy) return Promise.resolve(this.state);
    this.busy = true;
    return this.request("GET").catch(() => this.state).finally(() => { this.busy = false; });
  }

  start() {
    if (this.timer) return;
    this.refresh();
    this.timer = setInterval(() => this.refresh(), POLL_MS);
  }

  stop() {
    clearInterval(this.timer);
    this.timer = null;
  }
}

/** The playback control of a published recording (the same calls as PlaybackClient's,
 * answered by the static transport itself: web/transport/static_recording.js), plus
 * send("rate", r) and send("loop", on). getTransport(): the transport, once there is one. */
export class StaticPlaybackControl {
  constructor(getTransport) {
    this.getTransport = getTransport;
  }

  get state() {
    const t = this.getTransport();
    return t ? t.playbackState() : null;
  }

  async send(action, value) {
    const t = this.getTransport();
    if (!t) throw new Error("the recording is not open yet");
    switch (action) {
      case "play": return t.play();
      case "pause": return t.pause();
      case "toggle": return t.toggle();
      case "step": return t.step();
      case "seek": return t.seek(value);
      case "rate": return t.setRate(value);
      case "loop": return t.setLoop(value);
      default: throw new Error(`unknown playback action ${action}: play, pause, toggle, step, seek, rate or loop`);
    }
  }

  play() { return this.send("play"); }
  pause() { return this.send("pause"); }
  step() { return this.send("step"); }
  seek(frame) { return this.send("seek", frame); }
  toggle() { return this.send("toggle"); }
  start() { /* nothing to poll: the transport reports every change */ }
  stop() {}
}

/** The server's stream list (GET /api/streams): [{id, source, state?, ...}], [] on failure. */
export async function fetchStreams(url = "/api/streams") {
  try {
    const r = await fetch(url, { cache: "no-store" });
    if (!r.ok) return [];
    const list = await r.json();
    return Array.isArray(list) ? list.filter((s) => s && typeof s.id === "string") : [];
  } catch (_) {
    return [];
  }
}
