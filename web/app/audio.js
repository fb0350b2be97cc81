// The stream's sound (docs/AUDIO.md): audio records (docs/FORMAT.md 5.4) -> WebCodecs
// AudioDecoder (Opus, 48 kHz) -> WebAudio, each packet an AudioBufferSourceNode started at
// the context time that its capture timestamp maps to. That mapping is the page's media
// clock: the picture is presented against it while the sound plays (render_loop.js asks
// dueAt(captureTs)), so sound and picture of one capture instant come out together.
//
// - The clock: at the first packet (and after a re-anchor), capture time ts plays at
//   context time ts + offset, offset chosen so that the packet starts LEAD_S from now: the
//   lead absorbs network and decode jitter. A packet that would start in the past is
//   late (a main-thread stall longer than the lead): it plays at once and the lead grows by
//   its lateness (up to MAX_LEAD_S), a jitter buffer that learns the page's stalls. One
//   later than MAX_LEAD_S re-anchors (the source went back or resumed after a pause with its
//   own timestamps), as does one far ahead (a seek, a re-stamped resume). The clock runs only
//   while sound is scheduled (CLOCK_IDLE_S after the last packet ends, it stops holding frames).
// - The picture's pace: where the picture comes out later than its sound (decoding and
//   drawing take longer than LEAD_S: SwiftShader, a busy machine), the render loop asks the
//   sound to wait for it (retard()): the clock moves back by that much, once, up to MAX_LEAD_S.
// - Continuity: a packet that starts within JOIN_S of where the previous one ended is
//   scheduled back to back (no click from a sub-millisecond hole or overlap: re-stamped
//   sources jitter); larger holes stay holes and are counted (stats().gaps, maxGapMs).
// - Autoplay: the page starts muted (gain 0, the clock still runs where the browser lets the
//   context run) with a visible unmute button and a volume slider; where the context stays
//   suspended until a gesture, the picture is not held for the sound.
// - Where WebCodecs has no AudioDecoder (or no Opus), a notice says so once and the picture
//   plays alone.
// - Over WebRTC the sound may come as an RTP audio track instead (attachTrack, docs/AUDIO.md
//   "WebRTC viewers"): WebRTC's own jitter buffer plays it, through the same gain (mute and
//   volume), and stats().path says "webrtc-track" (else "records"). It sets no media clock:
//   the picture is then shown as it is decoded, not held for its sound. Its clicks are
//   found by an AudioWorklet (click_worklet.js), on the context's clock.

import { parseRecord } from "../transport/records.js";
import { errText } from "./messages.js";

export const LEAD_S = 0.2; // playout delay of the sound (and, while it plays, of the picture): main-thread stalls under it cost no sound
export const JOIN_S = 0.005; // holes and overlaps smaller than this are closed
const ONSET_LEVEL = 0.45; // a click: the decoded sound rises above this after ONSET_QUIET_S of quiet
const ONSET_QUIET_S = 0.2;
const MAX_EVENTS = 600;
const TRACK_ONSET_LEVEL = 0.25; // (the track is Opus twice over: its clicks peak at 0.35-0.6 over a tone of 0.1)
export const MAX_LEAD_S = 1.0; // the sound waits for a slow picture at most this long
// the sound sets the picture's clock only while it plays: this long after the last scheduled
// packet ends (the source stopped sending sound: a static player at another rate, a producer
// without it) frames are shown as they come again
const CLOCK_IDLE_S = 0.3;
// a packet further than this from where the previous one ended is a discontinuity (a loop, a
// seek, packets lost): the decoder is reset there, since WebCodecs' AudioDecoder stamps its
// output continuously from the first input after a reset, whatever the inputs' timestamps
// (re-stamped sources stay within 40 ms, docs/AUDIO.md)
const DISCONTINUITY_S = 0.045;

/** Whether this browser can play the stream's sound: {ok, reason}. */
export async function audioSupport(channels = 1) {
  if (typeof AudioDecoder === "undefined") return { ok: false, reason: "this browser has no WebCodecs AudioDecoder" };
  if (typeof AudioContext === "undefined") return { ok: false, reason: "this browser has no Web Audio" };
  try {
    const r = await AudioDecoder.isConfigSupported({ codec: "opus", sampleRate: 48000, numberOfChannels: channels });
    return r.supported ? { ok: true, reason: "" } : { ok: false, reason: "its WebCodecs AudioDecoder has no Opus" };
  } catch (e) {
    return { ok: false, reason: `its AudioDecoder refused Opus (${errText(e)})` };
  }
}

export class AudioPlayer {
  /** messages: the page's notices (messages.js); ui: where the controls go (ui.js);
   * muted: start muted (the default: autoplay rules). */
  constructor({ messages = null, parent = null, muted = true, volume = 1.0 } = {}) {
    this.messages = messages;
    this.muted = muted;
    this.volume = volume;
    this.ctx = null;
    this.gain = null;
    this.decoder = null;
    this.channels = 1;
    this.support = null; // null: not checked yet; then {ok, reason}
    this.offset = null; // context time = capture time + offset
    this.nextAt = null; // context time where the last scheduled packet ends
    this.soundUntil = null; // the same, never reset by a re-anchor: whether sound plays now
    this.lastIndex = null; // the last packet index pushed (a jump: packets the stream lacked, st.missing)
    this.nextInTs = null; // capture time where the last packet given to the decoder ends
    this.pending = []; // records that came while the support check ran
    this.st = { packets: 0, missing: 0, decoded: 0, late: 0, anchors: 0, jumps: 0, gaps: 0, maxGapMs: 0, joined: 0, errors: 0, retards: 0, resets: 0 };
    this.gapLog = []; // the last holes in the scheduled sound: {at: performance.now(), ms}
    this.extraLead = 0; // seconds the sound waits for the picture (retard)
    this.events = []; // {captureTs, outAt}: clicks found in the decoded sound (performance.now() times)
    this.quietSince = -Infinity;
    this.path = null; // how the sound comes: "records" | "webrtc-track" (null: none yet)
    this.track = null; // the WebRTC audio track, its source node, its media element, its click finder
    this.trackNodes = null;
    this.controls = parent ? this.makeControls(parent) : null;
  }

  // ---- controls ------------------------------------------------------------------------
  makeControls(parent) {
    const box = document.createElement("span");
    box.id = "tele360-audio";
    box.className = "tele360-audio";
    box.hidden = true; // shown with the first sound
    const button = document.createElement("button");
    button.id = "tele360-unmute";
    button.type = "button";
    button.addEventListener("click", () => this.setMuted(!this.muted));
    const slider = document.createElement("input");
    slider.id = "tele360-volume";
    slider.type = "range";
    slider.min = "0";
    slider.max = "1";
    slider.step = "0.05";
    slider.value = String(this.volume);
    slider.setAttribute("aria-label", "volume");
    slider.addEventListener("input", () => this.setVolume(Number(slider.value)));
    box.append(button, slider);
    parent.appendChild(box);
    const c = { box, button, slider };
    this.updateControls(c);
    return c;
  }

  updateControls(c = this.controls) {
    if (!c) return;
    c.button.textContent = this.muted ? "🔇 Unmute" : "🔊 Mute";
    c.button.setAttribute("aria-pressed", String(!this.muted));
    c.button.title = this.muted ? "The sound starts muted (autoplay rules): click to hear it" : "Mute the sound";
  }

  setMuted(muted) {
    this.muted = !!muted;
    if (!this.muted && this.ctx && this.ctx.state !== "running") this.ctx.resume().catch(() => {});
    this.applyGain();
    this.updateControls();
  }

  setVolume(v) {
    this.volume = Math.min(1, Math.max(0, Number(v) || 0));
    this.applyGain();
  }

  applyGain() {
    if (this.gain) this.gain.gain.value = this.muted ? 0 : this.volume;
  }

  // ---- input ---------------------------------------------------------------------------
  /** One audio record (its bytes), as it arrived. */
  push(u8) {
    let rec;
    try {
      ({ record: rec } = parseRecord(u8));
    } catch (e) {
      this.st.errors++;
      return;
    }
    this.st.packets++;
    if (this.path === null) this.path = "records";
    if (this.lastIndex !== null && rec.packetIndex !== this.lastIndex + 1 && rec.packetIndex !== 0) {
      this.st.missing += Math.max(0, rec.packetIndex - this.lastIndex - 1);
    }
    this.lastIndex = rec.packetIndex;
    if (this.support === null) {
      this.support = "checking";
      this.channels = rec.channels;
      audioSupport(rec.channels).then((s) => {
        this.support = s;
        if (!s.ok) {
          if (this.messages) this.messages.notice("audio-missing", `The stream has sound, but ${s.reason}: the picture plays without it.`);
          console.warn("tele360: no sound:", s.reason);
        } else this.open();
        const queued = this.pending;
        this.pending = [];
        if (s.ok) for (const r of queued) this.decode(r);
      });
    }
    if (this.support === "checking") {
      this.pending.push(rec);
      return;
    }
    if (this.support.ok) this.decode(rec);
  }

  /** The context and its gain (mute, volume): the records' and the track's output. */
  ensureContext() {
    if (this.ctx) return;
    this.ctx = new AudioContext({ sampleRate: 48000, latencyHint: "interactive" });
    this.gain = this.ctx.createGain();
    this.gain.connect(this.ctx.destination);
    this.applyGain();
  }

  open() {
    this.ensureContext();
    this.decoder = new AudioDecoder({
      output: (data) => this.onDecoded(data),
      error: (e) => {
        this.st.errors++;
        console.warn("tele360: audio decoder error:", errText(e));
        this.decoder = null;
      },
    });
    this.decoder.configure({ codec: "opus", sampleRate: 48000, numberOfChannels: this.channels });
    if (this.controls) this.controls.box.hidden = false;
  }

  decode(rec) {
    if (!this.decoder) {
      if (this.ctx) this.open(); // (after a decoder error: a fresh one)
      else return;
    }
    const dur = rec.samples / 48000;
    if (this.nextInTs !== null && Math.abs(rec.timestamp - this.nextInTs) > DISCONTINUITY_S) {
      this.st.resets++;
      this.decoder.reset(); // (what it still held belongs to the old timeline)
      this.decoder.configure({ codec: "opus", sampleRate: 48000, numberOfChannels: this.channels });
    }
    this.nextInTs = rec.timestamp + dur;
    // timestamps in microseconds of capture time: the output carries them back
    this.decoder.decode(new EncodedAudioChunk({
      type: "key", timestamp: Math.round(rec.timestamp * 1e6), duration: Math.round(rec.samples / 0.048), data: rec.packet,
    }));
  }

  onDecoded(data) {
    const ctx = this.ctx;
    const n = data.numberOfFrames;
    const buffer = ctx.createBuffer(data.numberOfChannels, n, data.sampleRate);
    for (let c = 0; c < data.numberOfChannels; c++) {
      const plane = new Float32Array(n);
      data.copyTo(plane, { planeIndex: c, format: "f32-planar" });
      buffer.copyToChannel(plane, c);
    }
    const ts = data.timestamp / 1e6;
    data.close();
    this.st.decoded++;
    this.schedule(buffer, ts);
  }

  /** Start `buffer` (captured from `ts`) at its place on the media clock. */
  schedule(buffer, ts) {
    const ctx = this.ctx;
    const now = ctx.currentTime;
    if (this.offset === null) this.anchor(ts, now);
    else if (ts + this.offset > now + LEAD_S + this.extraLead + 0.3) {
      this.st.jumps++; // (the source jumped ahead: a seek, a resumed pause, a stall of the server)
      this.anchor(ts, now);
    } // (a jump ahead: a seek, a resumed pause)
    let at = ts + this.offset;
    if (at < now - MAX_LEAD_S) {
      // later than any stall the lead absorbs: the source went back (a loop, a seek back) or
      // resumed after a pause with its own timestamps (a static recording): start again here
      this.st.jumps++;
      this.anchor(ts, now);
      at = ts + this.offset;
    }
    let cause = "hole"; // a hole in what the stream carried (packets missing or stamped apart)
    if (at < now + 0.002) {
      // late: the page could not decode it in time (a main-thread stall longer than the
      // lead). The sound goes that much later from here on (a jitter buffer that grows, up
      // to MAX_LEAD_S), so this packet still plays: one hole as long as the stall.
      this.st.late++;
      const grow = Math.min(now + 0.02 - at, Math.max(0, MAX_LEAD_S - LEAD_S - this.extraLead));
      this.extraLead += grow;
      this.offset += grow;
      at = ts + this.offset;
      cause = "late";
      if (at < now + 0.002) return; // later than the longest lead: a hole (counted at the next packet)
    }
    if (this.nextAt !== null) {
      const hole = at - this.nextAt;
      if (Math.abs(hole) <= JOIN_S) {
        at = this.nextAt;
        if (hole !== 0) this.st.joined++;
      } else if (hole > 0) {
        this.st.gaps++;
        this.st.maxGapMs = Math.max(this.st.maxGapMs, hole * 1000);
        this.gapLog.push({ at: performance.now(), ms: hole * 1000, cause });
        if (this.gapLog.length > 100) this.gapLog.shift();
      }
    }
    const src = ctx.createBufferSource();
    src.buffer = buffer;
    src.connect(this.gain);
    src.start(at);
    this.nextAt = at + buffer.duration;
    this.soundUntil = this.nextAt;
    this.findClicks(buffer, at, ts);
  }

  /** The picture comes out `ms` after its sound: make the sound wait that much more (once;
   * the hole this leaves is not counted as a gap). */
  retard(ms) {
    if (this.offset === null) return;
    const d = Math.min(ms / 1000, MAX_LEAD_S - LEAD_S - this.extraLead);
    if (d <= 0.001) return;
    this.extraLead += d;
    this.offset += d;
    this.nextAt = null;
    this.st.retards++;
  }

  anchor(ts, now) {
    this.offset = now + LEAD_S + this.extraLead - ts;
    this.nextAt = null;
    this.st.anchors++;
  }

  /** Clicks (the demo's footfalls) in a scheduled buffer: their capture time and the
   * performance.now() time they come out of the speaker (the sync measurement's audio side). */
  findClicks(buffer, at, ts) {
    const x = buffer.getChannelData(0);
    const rate = buffer.sampleRate;
    for (let i = 0; i < x.length; i++) {
      const t = ts + i / rate;
      if (Math.abs(x[i]) > ONSET_LEVEL) {
        if (t - this.quietSince >= ONSET_QUIET_S) {
          this.events.push({ captureTs: t, outAt: this.perfTimeOf(at + i / rate) });
          if (this.events.length > MAX_EVENTS) this.events.shift();
        }
        this.quietSince = t;
      }
    }
  }

  // ---- the sound as a WebRTC track ----------------------------------------------------------
  /** A remote audio track (web/transport/webrtc.js onTrack): played through the gain; a new
   * one (a reconnect) replaces the last. */
  attachTrack(track) {
    if (typeof AudioContext === "undefined") {
      if (this.messages) this.messages.notice("audio-missing", "The stream has sound, but this browser has no Web Audio: the picture plays without it.");
      return;
    }
    this.detachTrack();
    this.ensureContext();
    this.path = "webrtc-track";
    this.track = track;
    const stream = new MediaStream([track]);
    // Chromium sends a remote WebRTC stream into Web Audio only while a media element plays
    // it too: a muted one (the sound itself goes through the gain)
    const el = document.createElement("audio");
    el.muted = true;
    el.srcObject = stream;
    el.play().catch(() => {});
    const source = this.ctx.createMediaStreamSource(stream);
    source.connect(this.gain);
    const nodes = { el, source, finder: null };
    this.trackNodes = nodes;
    this.st.tracks = (this.st.tracks || 0) + 1;
    track.addEventListener("ended", () => { if (this.track === track) this.st.trackEnded = true; });
    if (this.controls) this.controls.box.hidden = false;
    if (this.ctx.audioWorklet) {
      this.ctx.audioWorklet.addModule(new URL("./click_worklet.js", import.meta.url)).then(() => {
        if (this.trackNodes !== nodes) return;
        const finder = new AudioWorkletNode(this.ctx, "tele360-click-finder", {
          numberOfInputs: 1, numberOfOutputs: 0, processorOptions: { level: TRACK_ONSET_LEVEL, quietS: ONSET_QUIET_S } });
        finder.port.onmessage = (ev) => {
          const { frame, level } = ev.data;
          this.events.push({ captureTs: null, outAt: this.perfTimeOf(frame / this.ctx.sampleRate), level });
          if (this.events.length > MAX_EVENTS) this.events.shift();
        };
        source.connect(finder);
        nodes.finder = finder;
      }).catch((e) => console.warn("tele360: no click finder for the audio track:", errText(e)));
    }
  }

  detachTrack() {
    const n = this.trackNodes;
    if (!n) return;
    try { n.source.disconnect(); } catch (_) { /* gone */ }
    if (n.finder) { try { n.finder.disconnect(); n.finder.port.onmessage = null; } catch (_) { /* gone */ } }
    n.el.pause();
    n.el.srcObject = null;
    this.trackNodes = null;
    this.track = null;
  }

  // ---- the media clock -------------------------------------------------------------------
  /** Whether the sound sets the clock now (it plays, or would if unmuted). */
  get clockRunning() {
    return !!(this.ctx && this.ctx.state === "running" && this.offset !== null && this.soundUntil !== null &&
      this.ctx.currentTime <= this.soundUntil + CLOCK_IDLE_S);
  }

  /** performance.now() time at which context time `t` reaches the speaker. */
  perfTimeOf(t) {
    const ot = this.ctx.getOutputTimestamp ? this.ctx.getOutputTimestamp() : null;
    if (ot && Number.isFinite(ot.contextTime) && Number.isFinite(ot.performanceTime) && ot.performanceTime > 0) {
      return ot.performanceTime + (t - ot.contextTime) * 1000;
    }
    const lat = (this.ctx.outputLatency || 0) + (this.ctx.baseLatency || 0);
    return performance.now() + (t - this.ctx.currentTime + lat) * 1000;
  }

  /** performance.now() time at which the sound captured at `captureTs` is heard (null while
   * the sound does not run the clock). */
  dueAt(captureTs) {
    if (!this.clockRunning || !Number.isFinite(captureTs)) return null;
    return this.perfTimeOf(captureTs + this.offset);
  }

  stats() {
    return { ...this.st, path: this.path, track: this.track ? this.track.readyState : null,
      muted: this.muted, volume: this.volume, running: this.clockRunning,
      state: this.ctx ? this.ctx.state : null, leadMs: Math.round((LEAD_S + this.extraLead) * 1000),
      gapLog: this.gapLog.slice(),
      support: this.support && this.support !== "checking" ? this.support : null };
  }

  close() {
    this.detachTrack();
    if (this.decoder && this.decoder.state !== "closed") this.decoder.close();
    if (this.ctx) this.ctx.close().catch(() => {});
  }
}
