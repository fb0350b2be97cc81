// The viewer application: wires the stream session (transport -> decoder, session.js), the
// GPU (gpu_session.js), the render loop (render_loop.js), the camera (camera_control.js) and
// the controls (controls.js) together, and holds the actions behind window.tele360 (api.js).
// Code map: docs/BROWSER.md.

import { chooseRendition } from "../decode/renditions.js";
import { downloadDataUrl } from "./ui.js";
import { CameraControl, unproject } from "./camera_control.js";
import { cameraFromJSON } from "../camera.js";
import { encodePNG } from "../gpu/pipeline.js";
import { DEFAULT_BASELINE } from "./config.js";
import { Messages, errText } from "./messages.js";
import { StreamSession, chooseDecoding } from "./session.js";
import { GpuSession } from "./gpu_session.js";
import { RenderLoop } from "./render_loop.js";
import { AudioPlayer } from "./audio.js";
import { AutoOrbit } from "./auto_orbit.js";
import { captureEyes, eyeAt, eyeViews, stereoMode } from "./stereo.js";
import { computeStats, infoRows, statusLine } from "./overlay.js";
import { setupControls, syncQualityUI, syncStereoUI } from "./controls.js";
import { FrameStats } from "./stats.js";
import { Reporter, viewerReport } from "./report.js";
import { Quality } from "./quality.js";
import { UrlSync, cameraParam, parseCameraParam, withParam } from "./url_state.js";
import { PlaybackClient, StaticPlaybackControl, fetchStreams } from "./playback.js";
import { QuiltDisplay } from "./quilt.js"; // ?display=quilt
import { XRPresenter, addXRButtons } from "../xr.js"; // WebXR

const STATUS_MS = 500; // the status line and the overlay refresh
const STREAMS_MS = 15000; // the stream picker's refresh

export class ViewerApp {
  constructor(config, ui) {
    this.config = config;
    this.ui = ui;
    this.canvas = ui.canvas;
    const decoding = chooseDecoding(config);
    this.state = {
      stream: config.stream,
      avOffsetMs: null, // picture presented minus its sound heard (render_loop.js), while the sound plays
      audioPath: null, // how the sound comes (audio.js): "records", "webrtc-track" (an RTP track), null: none yet
      frameIndex: -1,
      framesShown: 0,
      framesReceived: 0,
      framesDropped: 0,
      gaussians: 0,
      mode: decoding.mode,
      modeReason: decoding.reason,
      transport: config.transport,
      connection: "idle",
      decodeIn: config.worker ? "worker" : "main thread",
      header: null,
      codec: null,
      probe: null,
      message: null,
      notices: [],
      gaps: 0,
      recordErrors: 0,
      lastError: null,
      reconnects: 0,
      held: false,
      fps: 0,
      ready: false,
      present: null,
      stats: null, // the overlay's numbers as of the last refresh (window.tele360.stats: now)
      camera: null, // {kind, spec, view?, azimuth, elevation, distance, target, fovY}
      stereo: null,
      quality: null,
      autoOrbit: false,
      info: false,
      playback: null,
      streams: [],
      // live figures (stats.js), refreshed with the status line: glass-to-glass latency
      // (capture -> presented) p50 / p95 over the last few seconds, how far the picture on
      // screen is behind live, and whether that is live
      latencyMs: null,
      latencyP95Ms: null,
      behindMs: null,
      live: false,
      framesLate: 0,
      // a bitrate ladder (docs/FORMAT.md 5.3): the rung of the picture on screen (0 is the
      // best; null without a ladder), the ladder's size, the switches seen (each at a
      // keyframe) and the last one {from, to, frameIndex, keyframe}; rungPinned: ?rung=
      rung: null,
      rungs: null,
      rungPinned: config.rung ?? null,
      rungSwitches: 0,
      rungSwitch: null,
      reportsSent: 0,
    };
    this.decodedRung = undefined; // the rung of the last frame out of the decoder
    this.messages = new Messages(this.state, ui);
    this.cam = new CameraControl();
    this.cameraTouched = false; // the URL gets ?camera= once the camera was moved or set
    if (config.camera) {
      try {
        this.cam.set(parseCameraParam(config.camera));
        this.cameraTouched = true;
      } catch (e) {
        this.ui.notice("camera", `Ignoring the camera in the URL: ${errText(e)}`);
      }
    }
    if (config.offerRefused) this.messages.notice("offer", config.offerRefused);
    this.frameStats = new FrameStats();
    this.quality = new Quality({ scale: config.scale, dprCap: config.dpr, auto: config.autoscale });
    this.stereo = { mode: config.stereo || null, baseline: config.baseline ?? DEFAULT_BASELINE };
    this.quilt = QuiltDisplay.fromPage(this); // null unless ?display=quilt
    this.xr = new XRPresenter(this); // WebXR sessions
    addXRButtons(this, this.xr).catch(() => {});
    this.autoOrbit = new AutoOrbit({ speed: config.orbitSpeed, turn: (deg) => this.moveCamera((c) => c.orbitBy(deg, 0), false) });
    this.urlSync = new UrlSync(() => (this.cameraTouched ? cameraParam(this.cam, this.cameraJson()) : null));
    if (config.embedded) this.urlSync.enabled = false; // the page's URL belongs to the page that embeds the player
    this.decoderStats = null;
    this.playback = null;
    this.seekDragging = false;
    this.renderLoop = new RenderLoop(this);
    this.gpu = new GpuSession({
      config, state: this.state, messages: this.messages,
      canvas: () => this.canvas,
      replaceCanvas: () => this.replaceCanvas(),
      onLayout: () => this.cam.reset(),
      onReady: () => this.requestRender(),
      onRecovered: () => {
        if (!this.state.header) return;
        this.renderLoop.redrawLast();
        this.gpu.ensurePipeline(this.state.header);
      },
    });
    // the stream's sound (web/app/audio.js): starts muted, its controls in the HUD
    this.audio = new AudioPlayer({ messages: this.messages, parent: ui.hud, muted: true });
    this.session = new StreamSession({
      config, state: this.state, ui, messages: this.messages,
      onAudio: (buf) => this.audio.push(buf instanceof Uint8Array ? buf : new Uint8Array(buf)),
      onAudioTrack: (track) => {
        this.audio.attachTrack(track);
        this.state.audioPath = this.audio.path;
      },
      onRecord: (buf) => this.frameStats.onRecord(buf), // before the buffer moves to the worker
      onDecoderMessage: (m) => this.onDecoderMessage(m),
      onConnection: () => queueMicrotask(() => this.refreshStatus()),
      onPlayback: (st) => this.onPlaybackState(st),
    });
  }

  /** A playback session's state (the server's, or a published recording's player). */
  onPlaybackState(st) {
    this.state.playback = st;
    this.ui.setPlayback(st, this.state.frameIndex, this.seekDragging);
  }

  // ---- start-up ------------------------------------------------------------------------
  async start() {
    // sets config.ws (or server-decoded mode); a published recording chooses among its manifest's (session.js)
    if (!this.config.manifest) await chooseRendition(this.config, this.state);
    this.ui.setMode(this.state.mode, this.state.modeReason);
    this.ui.setStatus("checking WebGPU…");
    if (!(await this.gpu.open())) return false;
    this.setupCanvas();
    this.attachCamera(this.canvas);
    setupControls(this);
    syncQualityUI(this.ui, this.quality);
    this.setStereo(this.stereo.mode, this.stereo.baseline);
    this.setInfo(this.config.info);
    if (this.config.autoOrbit) this.setAutoOrbit(true);
    this.cameraChanged(false);
    this.setupPlayback();
    if (!this.config.manifest) { // a static host has no stream list
      this.refreshStreams();
      this.streamsTimer = setInterval(() => this.refreshStreams(), STREAMS_MS);
    }
    this.session.start().catch((e) => this.fatal("error", "The recording could not be opened", errText(e)));
    this.statusTimer = setInterval(() => this.refreshStatus(), STATUS_MS);
    const totals = { dropped: 0, late: 0 };
    this.reporter = new Reporter({
      // (fps only once the meter covers a whole window of presenting: a page building its
      // first GPU pipeline, or just back from a hold or a pause, is not too slow)
      build: () => viewerReport(this.stats(), totals, { presenting: this.presenting() && this.renderLoop.fps.settled() }),
      send: (text) => this.session.sendReport(text),
    });
    this.reporter.start();
    this.refreshStatus();
    this.state.ready = true;
    return true;
  }

  fatal(kind, title, text) {
    this.messages.fatal(kind, title, text);
  }

  notice(kind, text) {
    this.messages.notice(kind, text);
  }

  /** The canvas follows its element's size, the window's devicePixelRatio and the render
   * scale (quality.js). */
  setupCanvas() {
    this.resizeCanvas = () => {
      const canvas = this.canvas;
      const max = this.gpu.device.limits.maxTextureDimension2D;
      let [w, h] = this.quality.size(canvas.clientWidth || 640, canvas.clientHeight || 480, window.devicePixelRatio || 1, max);
      if (this.quilt && this.quilt.size) [w, h] = this.quilt.size.map((v) => Math.min(max, v)); // ?quilt_size
      w = Math.max(16, w);
      h = Math.max(16, h);
      if (canvas.width !== w || canvas.height !== h) {
        canvas.width = w;
        canvas.height = h;
        this.requestRender();
        this.cameraChanged(false);
      }
      this.state.quality = { ...this.quality.describe(), width: w, height: h, cssWidth: canvas.clientWidth, cssHeight: canvas.clientHeight,
        devicePixelRatio: window.devicePixelRatio || 1 };
    };
    this.resizeCanvas();
    this.resizeObserver = new ResizeObserver(this.resizeCanvas);
    this.resizeObserver.observe(this.canvas);
    window.addEventListener("resize", this.resizeCanvas); // a devicePixelRatio change (zoom, another screen) too
  }

  /** A fresh canvas element with the same id (a canvas keeps its first context type). */
  replaceCanvas() {
    const old = this.canvas;
    const c = old.cloneNode(false);
    c.width = old.width;
    c.height = old.height;
    old.replaceWith(c);
    this.canvas = c;
    this.ui.canvas = c;
    this.attachCamera(c);
    this.resizeObserver.disconnect();
    this.resizeObserver.observe(c);
  }

  requestRender() {
    this.renderLoop.request();
  }

  // ---- decoder messages ------------------------------------------------------------------
  onDecoderMessage(m) {
    const s = this.state;
    switch (m.type) {
      case "header":
        s.header = m.header;
        s.codec = m.header.codec;
        s.rungs = Array.isArray(m.header.extra && m.header.extra.ladder) ? m.header.extra.ladder.length : null;
        // (a rung switch, m.rungSwitch, keeps the layout: what follows changes nothing then)
        this.cam.headerTarget = m.header.extra && Array.isArray(m.header.extra.target) ? m.header.extra.target.map(Number) : null;
        this.ui.setViews(m.header.views, (i) => this.snapView(i));
        if (s.connection !== "closed") s.connection = "open";
        this.messages.streamBack();
        this.gpu.ensurePipeline(m.header);
        // the server opens this viewer's playback session before it sends the header: poll
        // its control from now on (earlier, GET .../sessions/ID/control is a 404)
        if (this.playback) this.playback.start();
        break;
      case "probe":
        s.probe = m;
        break;
      case "planes":
      case "decoded":
        this.noteRung(m.meta);
        this.frameStats.onDecoded(m.meta);
        if (m.stats) this.decoderStats = m.stats;
        s.framesReceived++;
        this.renderLoop.push(m);
        break;
      case "gap":
        s.gaps++;
        break;
      case "record-error":
        s.recordErrors++;
        s.lastError = `${m.name || "RecordError"}: ${m.message}`;
        console.warn("tele360: record refused:", s.lastError);
        break;
      default:
        break;
    }
  }

  /** A frame out of the decoder: a frame of another rung than the last one is a rung switch
   * (the server switches at keyframes: this is the new rung's first frame). */
  noteRung(meta) {
    const r = meta.rung ?? null;
    if (this.decodedRung !== undefined && r !== this.decodedRung && r !== null && this.decodedRung !== null) {
      this.state.rungSwitches++;
      this.state.rungSwitch = { from: this.decodedRung, to: r, frameIndex: meta.frameIndex, keyframe: meta.keyframe };
    }
    this.decodedRung = r;
  }

  /** A new frame is on the GPU: the camera learns where the performer is (first frame). */
  learnStreamCameras(meta) {
    const fresh = !this.cam.frame;
    this.cam.learn(meta.cameras, meta.ranges);
    this.cam.updateStreamCameras(meta.cameras);
    if (fresh) this.cameraChanged(false);
  }

  /** A new frame was drawn (render_loop.js). */
  onFrameShown(meta) {
    this.session.frameShown(meta);
    const rung = meta.rung ?? null;
    if (rung !== this.state.rung) {
      this.state.rung = rung;
      queueMicrotask(() => this.refreshStatus()); // the HUD says the new rung at once
    }
    if (this.state.playback) this.ui.setPlayback(this.state.playback, meta.frameIndex, this.seekDragging);
    this.ui.snapshot.disabled = false;
  }

  // ---- status and overlay ----------------------------------------------------------------
  stats() {
    return computeStats(this);
  }

  /** Frames go on screen as they come: not held, not a paused playback. Presenting again
   * restarts the fps meter. */
  presenting() {
    const pb = this.state.playback;
    const on = !this.state.held && (!pb || pb.state === "playing");
    if (on && this.wasPresenting === false) this.renderLoop.fps.reset();
    this.wasPresenting = on;
    return on;
  }

  refreshStatus() {
    this.presenting(); // (notes a hold or a pause ending)
    const st = this.stats();
    const s = this.state;
    s.fps = st.fps;
    s.stats = st;
    s.latencyMs = st.glassToGlass.p50;
    s.latencyP95Ms = st.glassToGlass.p95;
    s.behindMs = st.behindMs;
    s.live = st.live;
    s.framesLate = st.glassToGlass.late;
    s.audioPath = this.audio.path;
    if (this.reporter) s.reportsSent = this.reporter.sent;
    this.ui.setStatus(statusLine(this.state, st));
    if (this.state.info) this.ui.setInfo(infoRows(st));
  }

  setInfo(on) {
    this.state.info = !!on;
    this.ui.info.hidden = !on;
    this.ui.setPressed(this.ui.infoToggle, !!on);
    if (on) this.ui.setInfo(infoRows(this.stats()));
    return this.state.info;
  }

  // ---- camera ------------------------------------------------------------------------------
  attachCamera(canvas) {
    this.cam.onGesture = () => {
      this.cameraTouched = true;
      if (this.autoOrbit.on) this.setAutoOrbit(false);
    };
    this.cam.onDoubleClick = (x, y) => { this.recentreAt(x, y).catch((e) => console.warn("tele360: re-centre failed:", e)); };
    this.cam.attach(canvas, () => {
      this.requestRender();
      this.cameraChanged();
    });
  }

  cameraJson() {
    return this.cam.camera(this.canvas.width, this.canvas.height);
  }

  /** The camera moved or was set: the view buttons, state.camera and, for a change made by
   * the user or the API (not a resize, not the first frame), the URL (throttled). A link
   * stays as it was opened until the camera moves. */
  cameraChanged(byUser = true) {
    this.state.camera = this.cam.info();
    this.ui.markView(this.cam.kind === "view" ? this.cam.viewIndex : -1);
    if (byUser && this.cameraTouched) this.urlSync.changed();
  }

  /** Move the camera as an orbit (keys, auto-orbit): move(cam) changes this.cam; a user
   * move stops the auto-orbit. */
  moveCamera(move, byUser = true) {
    if (this.cam.kind !== "orbit") this.cam.toOrbit(this.canvas.width, this.canvas.height);
    else if (byUser) this.cam.orbit = this.cam.resolvedOrbit();
    this.cameraTouched = true;
    if (byUser && this.autoOrbit.on) this.setAutoOrbit(false);
    move(this.cam);
    this.requestRender();
    this.cameraChanged();
  }

  setCamera(spec) {
    this.cam.set(typeof spec === "string" ? parseCameraParam(spec) ?? "default" : spec);
    this.cameraTouched = spec !== "default" && spec !== null && spec !== undefined;
    if (!this.cameraTouched) this.urlSync.flush();
    this.requestRender();
    this.cameraChanged();
    return this.cameraJson();
  }

  snapView(i) {
    const n = this.cam.viewCount || (this.state.header ? this.state.header.views : 0);
    if (!(i >= 0 && i < n)) return false;
    if (this.autoOrbit.on) this.setAutoOrbit(false);
    this.setCamera(`view:${i}`);
    return true;
  }

  resetView() {
    if (this.autoOrbit.on) this.setAutoOrbit(false);
    this.setCamera("default");
  }

  /** Double-click / double-tap: re-centre the orbit on the Gaussian depth under the
   * pointer (pipeline.pickDepth: where the composited alpha reaches 0.5), in the stereo eye
   * under it, or on the performer centre when nothing solid is there. */
  async recentreAt(clientX, clientY) {
    await this.whenReady();
    const r = this.canvas.getBoundingClientRect();
    const u = ((clientX - r.left) * this.canvas.width) / Math.max(1, r.width);
    const v = ((clientY - r.top) * this.canvas.height) / Math.max(1, r.height);
    let cam = this.cameraJson();
    let pu = u;
    if (this.stereo.mode) ({ camera: cam, u: pu } = eyeAt(this.eyeViews(cam), u));
    const pick = await this.gpu.enqueue(() => this.gpu.pipeline.pickDepth(cam, pu, v));
    const point = pick ? unproject(cameraFromJSON(cam), pu, v, pick.depth) : this.cam.frameOrDefault().target.slice();
    this.cameraTouched = true;
    if (this.autoOrbit.on) this.setAutoOrbit(false);
    const c = this.cameraJson();
    this.cam.recentre(point, c.width, c.height);
    this.state.lastRecentre = { u, v, picked: !!pick, depth: pick ? pick.depth : null, point };
    this.requestRender();
    this.cameraChanged();
    return this.state.lastRecentre;
  }

  setAutoOrbit(on) {
    if (on && this.cam.kind !== "orbit") this.cam.toOrbit(this.canvas.width, this.canvas.height);
    if (on) this.cameraTouched = true;
    this.state.autoOrbit = this.autoOrbit.set(on);
    this.ui.setPressed(this.ui.autoOrbit, this.state.autoOrbit);
    return this.state.autoOrbit;
  }

  /** The page URL with the current camera (what 'Copy link' copies). */
  link() {
    const v = cameraParam(this.cam, this.cameraJson());
    return `${location.origin}${location.pathname}${withParam(location.search, "camera", v)}${location.hash}`;
  }

  async copyLink() {
    this.cameraTouched = true;
    this.urlSync.flush();
    const url = this.link();
    const field = this.ui.link;
    field.value = url;
    let copied = false;
    try {
      if (navigator.clipboard && window.isSecureContext) {
        await navigator.clipboard.writeText(url);
        copied = true;
      }
    } catch (_) { /* permission refused: select the text instead */ }
    if (!copied) {
      field.hidden = false;
      field.focus();
      field.select();
      try { copied = document.execCommand && document.execCommand("copy"); } catch (_) { copied = false; }
    }
    this.notice("link", copied ? "Link to this view copied." : "Copy this link (selected below).");
    clearTimeout(this.linkTimer);
    this.linkTimer = setTimeout(() => { field.hidden = true; this.notice("link", null); }, copied ? 3000 : 20000);
    return url;
  }

  // ---- stereo and quality ------------------------------------------------------------------
  /** Side-by-side stereo: null (off), "parallel" or "cross"; baseline in world units. */
  setStereo(mode, baseline) {
    this.stereo.mode = stereoMode(mode);
    if (Number.isFinite(baseline)) this.stereo.baseline = Math.max(0, baseline);
    this.state.stereo = this.stereo.mode ? { mode: this.stereo.mode, baseline: this.stereo.baseline } : null;
    syncStereoUI(this.ui, this.stereo);
    this.requestRender();
    return this.state.stereo;
  }

  eyeViews(center, baseline = this.stereo.baseline, mode = this.stereo.mode || "parallel") {
    return eyeViews(center, baseline, mode);
  }

  setQuality({ scale, dprCap, auto } = {}) {
    if (scale !== undefined && scale !== null) this.quality.setScale(scale);
    if (dprCap !== undefined && dprCap !== null) this.quality.setDprCap(dprCap);
    if (auto !== undefined && auto !== null) this.quality.setAuto(auto);
    syncQualityUI(this.ui, this.quality);
    this.resizeCanvas();
    return this.state.quality;
  }

  // ---- capture -------------------------------------------------------------------------------
  /** opts: nothing (the current view at the canvas size), a camera (JSON: at its own size;
   * "orbit:..." / "view:I": at the canvas size) or {camera?, width?, height?, stereo?, quilt?}
   * (quilt: false, one view instead of the quilt in ?display=quilt). */
  async capture(opts) {
    let camera = null;
    let w = null;
    let h = null;
    if (opts && typeof opts === "object" && !("rotation" in opts) && ("camera" in opts || "width" in opts || "height" in opts || "stereo" in opts || "quilt" in opts)) {
      if (opts.width) w = Math.trunc(opts.width);
      if (opts.height) h = Math.trunc(opts.height);
      if (opts.camera) camera = opts.camera;
    } else if (opts) {
      camera = opts;
    }
    await this.whenReady();
    return this.gpu.enqueue(async () => {
      let cam;
      if (camera) {
        const c = new CameraControl();
        c.frame = this.cam.frame;
        c.cameras = this.cam.cameras;
        c.set(camera);
        if (c.kind === "json") {
          w = w || c.json.width;
          h = h || c.json.height;
        }
        cam = c.camera(w || this.canvas.width, h || this.canvas.height);
      } else {
        cam = this.cam.camera(w || this.canvas.width, h || this.canvas.height);
      }
      if (this.quilt && !(opts && opts.quilt === false)) return this.quilt.capture(cam);
      const stereo = opts && typeof opts === "object" && "stereo" in opts ? stereoMode(opts.stereo) : this.stereo.mode;
      const p = this.gpu.pipeline;
      if (!stereo) return p.capture(cam, cam.width, cam.height);
      return encodePNG(await captureEyes(p, cam, this.stereo.baseline, stereo), cam.width, cam.height);
    });
  }

  async whenReady() {
    if (this.gpu.pipelinePromise) await this.gpu.pipelinePromise;
    if (!this.gpu.pipeline) throw new Error("no stream header yet: nothing to show");
    if (!this.renderLoop.current) await this.renderLoop.waitForFrame(null);
  }

  async readbackCodes() {
    await this.whenReady();
    return this.gpu.enqueue(() => this.gpu.pipeline.readbackCodes());
  }

  async saveSnapshot() {
    try {
      const url = await this.capture();
      downloadDataUrl(url, `tele360-${this.config.stream}-frame${this.state.frameIndex}.png`);
    } catch (e) {
      this.notice("snapshot", `Snapshot failed: ${errText(e)}`);
    }
  }

  // ---- playback and streams ------------------------------------------------------------
  setupPlayback() {
    const c = this.config;
    if (c.manifest) {
      // a published recording: the static transport plays it (web/transport/static_recording.js)
      this.playback = new StaticPlaybackControl(() => this.session.transport);
      return;
    }
    if (!c.control || c.controls === false) return;
    this.playback = new PlaybackClient(c.control, {
      initial: c.playback || null,
      onState: (st) => this.onPlaybackState(st),
      onError: (msg) => this.notice("playback", msg),
    });
    if (c.playback) {
      this.state.playback = c.playback;
      this.ui.setPlayback(c.playback, -1, false);
    }
    // polling starts with the stream's header (onDecoderMessage)
  }

  /** "play" | "pause" | "toggle" | "step" | "seek" (frame): the server's playback control;
   * a published recording's also "rate" (frame: the rate) and "loop" (frame: on). */
  async playbackAction(action, frame) {
    if (!this.playback) throw new Error("this stream has no playback controls (it is live)");
    this.notice("playback", null);
    if (action === "toggle") return this.playback.toggle();
    return this.playback.send(action, frame);
  }

  async refreshStreams() {
    const list = await fetchStreams(this.config.streams || "/api/streams");
    this.state.streams = list.map((s) => s.id);
    this.ui.setStreams(list, this.config.stream, (id) => this.switchStream(id));
  }

  /** Open another stream (the stream picker): its viewer page, keeping the URL's settings
   * but not the camera (another scene). */
  switchStream(id) {
    if (id === this.config.stream) return;
    const search = withParam(withParam(location.search, "camera", null), "stream", null);
    location.assign(`/view/${encodeURIComponent(id)}${search}`);
  }

  close() {
    clearInterval(this.statusTimer);
    clearInterval(this.streamsTimer);
    if (this.reporter) this.reporter.stop();
    if (this.playback) this.playback.stop();
    this.setAutoOrbit(false);
    this.renderLoop.close();
    this.gpu.close();
    this.session.close();
    this.audio.close();
  }
}
