// Playback of a published recording from a static file host (docs/PUBLISH.md).
// Mirrors viewer_py/format/manifest.py (MANIFEST_FORMAT, MANIFEST_VERSION, check_manifest).
// The manifest (docs/FORMAT.md 10), then the records of one GOP at
// a time, by HTTP Range from the one recording file (layout "ranges") or as the GOP's own
// file (layout "segments"). The records go to the same decoder as the WebSocket's.
//
//   const m = await loadManifest(url);                  // checked; StaticError when not
//   const t = new StaticRecording({manifestUrl, manifest, stream: m.streams[k], onRecord,
//                                  onState, onPlayback, autoplay, loop, rate});
//   t.start(); t.play(); t.pause(); t.step(); t.seek(frame); t.setRate(r); t.setLoop(on);
//   t.close();
//
// Start: one request for the stream header and the first GOP (contiguous in the file), so
// the first frame needs the manifest's round trip plus one round trip of one GOP's bytes.
// A seek fetches only the GOP holding the frame; playing keeps at most PREFETCH_GOPS GOPs
// ahead of the play head and aborts (AbortController) fetches the play head left behind.
//
// Sound (docs/AUDIO.md): a GOP's bytes hold the audio records that go with its frames (each
// lies before its frame); they are handed to onAudio just before their frame, while playing
// at rate 1 only (stepping, seeking and other rates are silent: sound at another speed
// would need resampling the source does not carry).
//
// onState(state, info) as the WebSocket's: "connecting", "open", "failed" {why, reason, url}
// (why: "no-range" | "network" | "http" | "truncated" | "damaged" | "mismatch"); a failure
// is also one console line naming the URL and the problem. onPlayback(st): the playback
// state {state: playing | paused | ended, frame_index, frame_count, first_frame, last_frame,
// fps, rate, loop} (what the server's playback control answers, plus rate and loop).

import { parseRecord } from "./records.js";

export const MANIFEST_FORMAT = "tele360-manifest";
export const MANIFEST_VERSION = 1;
export const PREFETCH_GOPS = 2; // GOPs fetched ahead of the play head (bounded: memory, wasted bytes on a seek)
export const MAX_RATE = 8;
const CATCH_UP_MS = 1000; // a player with sound hands out the frames a page stall held back, up to this far

export class StaticError extends Error {
  constructor(why, url, message) {
    super(`${url}: ${message}`);
    this.name = "StaticError";
    this.why = why;
    this.url = url;
  }
}

function crossOriginHint(url) {
  let cross = false;
  try {
    cross = typeof location !== "undefined" && new URL(url, location.href).origin !== location.origin;
  } catch (_) { /* not a URL: the fetch said so */ }
  return cross
    ? "the host is on another origin and most likely refused CORS: it must answer with Access-Control-Allow-Origin " +
      "(and Access-Control-Expose-Headers: Content-Range, Content-Length) for this page's origin"
    : "the host is unreachable or refused the connection";
}

async function fetchChecked(fetchFn, url, init, what) {
  let r;
  try {
    r = await fetchFn(url, init);
  } catch (e) {
    if (e && e.name === "AbortError") throw e;
    throw new StaticError("network", url, `the ${what} could not be fetched (${e && e.message ? e.message : e}): ${crossOriginHint(url)}`);
  }
  return r;
}

/** The manifest at `url`, checked (what check_manifest checks in Python). */
export async function loadManifest(url, { fetchFn = fetch } = {}) {
  const r = await fetchChecked(fetchFn, url, {}, "manifest");
  if (!r.ok) throw new StaticError("http", url, `the manifest could not be fetched: HTTP ${r.status}`);
  let m;
  try {
    m = await r.json();
  } catch (e) {
    throw new StaticError("mismatch", url, `the manifest is not JSON (${e.message})`);
  }
  return checkManifest(m, url);
}

export function checkManifest(m, url) {
  const bad = (text) => new StaticError("mismatch", url, text);
  if (!m || m.format !== MANIFEST_FORMAT) throw bad(`not a tele360 manifest (missing "format": "${MANIFEST_FORMAT}")`);
  if (m.manifest_version !== MANIFEST_VERSION) {
    throw bad(`manifest version ${m.manifest_version}: this player reads version ${MANIFEST_VERSION} (update the player or republish)`);
  }
  for (const k of ["frames", "fps", "views", "tile_width", "tile_height", "streams", "layout"]) {
    if (!(k in m)) throw bad(`the manifest has no "${k}"`);
  }
  if (!Array.isArray(m.streams) || !m.streams.length) throw bad("the manifest lists no streams");
  for (const s of m.streams) {
    const rows = s.keyframes || [];
    if (!rows.length) throw bad(`stream ${s.url} has no keyframe table`);
    const frames = rows.reduce((a, r) => a + r.frames, 0);
    if (frames !== m.frames) throw bad(`stream ${s.url}: its keyframe table covers ${frames} frames, the manifest says ${m.frames}`);
    let at = s.header.offset + s.header.length;
    for (const r of rows) {
      if (r.offset !== at) throw bad(`stream ${s.url}: its GOPs do not tile the file (GOP of frame ${r.frame} at byte ${r.offset}, expected ${at})`);
      at += r.length;
    }
    if (at !== s.bytes) throw bad(`stream ${s.url}: its GOPs end at byte ${at}, the file has ${s.bytes}`);
  }
  return m;
}

/** The streams of a manifest a player may choose from: those of `rung` (0 the best; a
 * manifest without a ladder has rung null), primary codec first. */
export function streamsOfRung(m, rung = 0) {
  const rungs = m.streams.filter((s) => s.rung !== null && s.rung !== undefined);
  return rungs.length ? m.streams.filter((s) => s.rung === rung) : m.streams;
}

export class StaticRecording {
  constructor({ manifestUrl, manifest, stream, onRecord, onAudio = null, onState = () => {}, onPlayback = () => {}, fetchFn = fetch,
    autoplay = true, loop = true, rate = 1, prefetchGops = PREFETCH_GOPS }) {
    this.kind = "static";
    this.manifest = manifest;
    this.stream = stream;
    this.url = new URL(stream.url, manifestUrl).href;
    this.base = manifestUrl;
    this.onRecord = onRecord;
    this.onAudio = onAudio; // audio records (bytes), or null: the sound is left out
    this.onState = onState;
    this.onPlayback = onPlayback;
    this.fetchFn = fetchFn;
    this.autoplay = autoplay;
    this.loop = !!loop;
    this.rate = clampRate(rate);
    this.prefetchGops = Math.max(0, prefetchGops);
    this.rows = stream.keyframes;
    this.gops = new Map(); // GOP number -> {promise, controller, records: [{frameIndex, keyframe, bytes, audio}] | null}
    this.gop = 0; // the play head: GOP and position in it of the NEXT frame to hand out
    this.pos = 0;
    this.lastIndex = null; // frame index of the last frame handed out
    this.state = "paused";
    this.shown = false; // the first frame is on screen (firstShown)
    this.timer = null;
    this.closed = false;
    this.failed = null;
    this.seq = 0; // bumps on every seek: a feed of an older one stops
    this.stats = { requests: 0, bytes: 0, aborted: 0, gopsFetched: 0, records: 0, seeks: 0, audio: 0 };
  }

  // ---- fetching --------------------------------------------------------------------------------
  /** The bytes [offset, offset + length) of the stream (a Range request, or a segment file). */
  async fetchBytes(offset, length, { url = null, signal } = {}) {
    const ranged = !url;
    const target = ranged ? this.url : new URL(url, this.base).href;
    const init = { signal, cache: "no-store" };
    if (ranged) init.headers = { Range: `bytes=${offset}-${offset + length - 1}` };
    this.stats.requests++;
    const r = await fetchChecked(this.fetchFn, target, init, ranged ? "recording" : "segment");
    if (ranged && r.status === 200) {
      r.body && r.body.cancel().catch(() => {});
      throw new StaticError("no-range", target, "the host ignored the Range request (HTTP 200, the whole file, instead of " +
        "206 Partial Content): serve the folder from a host with Range support (nginx, S3, GitHub Pages, a CDN) or " +
        "publish it with --layout segments");
    }
    if (r.status === 416) throw new StaticError("truncated", target, `the file ends before byte ${offset} (HTTP 416): it is shorter than the manifest says (${this.stream.bytes} bytes); upload it again`);
    if (!r.ok) throw new StaticError("http", target, `HTTP ${r.status} for bytes ${offset}..${offset + length - 1}`);
    const total = ranged ? /\/(\d+)\s*$/.exec(r.headers.get("content-range") || "") : null;
    if (total && Number(total[1]) !== this.stream.bytes) {
      const n = Number(total[1]);
      throw new StaticError(n < this.stream.bytes ? "truncated" : "mismatch", target,
        `the file has ${n} bytes, the manifest says ${this.stream.bytes}: ` +
        (n < this.stream.bytes ? "it was cut short (upload it again)" : "the manifest belongs to another recording (publish again)"));
    }
    const buf = new Uint8Array(await r.arrayBuffer());
    this.stats.bytes += buf.length;
    if (buf.length < length) {
      throw new StaticError("truncated", target, `got ${buf.length} bytes of ${length} from byte ${offset}: the file is cut short (upload it again)`);
    }
    return buf.length > length ? buf.subarray(0, length) : buf;
  }

  /** Split `buf` (the bytes of GOP `g`) into its frame records, checked against its row;
   * each frame carries the audio records before it (`audio`), the last one those after it too. */
  gopRecords(g, buf, url) {
    const row = this.rows[g];
    const out = [];
    let sound = [];
    let off = 0;
    while (off < buf.length) {
      let parsed;
      try {
        parsed = parseRecord(buf.subarray(off));
      } catch (e) {
        throw new StaticError("damaged", url, `the record at byte ${row.offset + off} (GOP of frame ${row.frame}) is damaged: ${e.message}`);
      }
      const rec = parsed.record;
      if (rec.kind === "audio") {
        sound.push(buf.slice(off, off + parsed.consumed));
        off += parsed.consumed;
        continue;
      }
      if (rec.kind !== "frame") throw new StaticError("mismatch", url, `byte ${row.offset + off} holds a ${rec.kind} record, not a frame: the manifest does not match the recording (publish again)`);
      out.push({ frameIndex: rec.frameIndex, keyframe: rec.keyframe, bytes: buf.slice(off, off + parsed.consumed), audio: sound, after: [] });
      sound = [];
      off += parsed.consumed;
    }
    if (out.length) out[out.length - 1].after = sound; // (the sound after the recording's last frame)
    if (!out.length || !out[0].keyframe || out[0].frameIndex !== row.frame || out.length !== row.frames) {
      throw new StaticError("mismatch", url, `the bytes of the GOP of frame ${row.frame} hold ${out.length} records from frame ` +
        `${out.length ? out[0].frameIndex : "-"}${out.length && !out[0].keyframe ? " (not a keyframe)" : ""}, the manifest says ` +
        `${row.frames} from keyframe ${row.frame}: the manifest does not match the recording (publish again)`);
    }
    return out;
  }

  /** GOP g's records (fetched once; `first`: the bytes came with the header). */
  loadGop(g) {
    let e = this.gops.get(g);
    if (e) return e.promise;
    const row = this.rows[g];
    const controller = new AbortController();
    e = { controller, records: null };
    e.promise = this.fetchBytes(row.offset, row.length, { url: row.url, signal: controller.signal }).then((buf) => {
      this.stats.gopsFetched++;
      e.records = this.gopRecords(g, buf, row.url ? new URL(row.url, this.base).href : this.url);
      return e.records;
    });
    e.promise.catch(() => {});
    this.gops.set(g, e);
    return e.promise;
  }

  /** Keep the GOP at the play head and, while playing, PREFETCH_GOPS ahead (wrapping when
   * looping: a paused player fetches nothing ahead); abort the rest. */
  prefetch() {
    const want = new Set();
    const ahead = this.state === "playing" ? this.prefetchGops : 0;
    for (let k = 0; k <= ahead; k++) {
      let g = this.gop + k;
      if (g >= this.rows.length) {
        if (!this.loop) break;
        g %= this.rows.length;
      }
      want.add(g);
    }
    for (const [g, e] of this.gops) {
      if (want.has(g)) continue;
      if (!e.records) {
        e.controller.abort();
        this.stats.aborted++;
      }
      this.gops.delete(g);
    }
    for (const g of want) this.loadGop(g).catch((err) => this.fail(err));
  }

  // ---- start and the play head ---------------------------------------------------------------
  async start() {
    this.onState("connecting", { attempt: 1, url: this.url });
    const h = this.stream.header;
    const r0 = this.rows[0];
    try {
      let headerBytes;
      if (!h.url && !r0.url && h.offset + h.length === r0.offset) {
        // one request: the header and the first GOP are contiguous
        const controller = new AbortController();
        const e = { controller, records: null };
        const both = this.fetchBytes(h.offset, h.length + r0.length, { signal: controller.signal });
        e.promise = both.then((buf) => {
          this.stats.gopsFetched++;
          e.records = this.gopRecords(0, buf.subarray(h.length), this.url);
          return e.records;
        });
        e.promise.catch(() => {});
        this.gops.set(0, e);
        headerBytes = (await both).slice(0, h.length);
      } else {
        const [hb] = await Promise.all([this.fetchBytes(h.offset, h.length, { url: h.url }), this.loadGop(0)]);
        headerBytes = hb;
      }
      this.checkHeader(headerBytes, h.url ? new URL(h.url, this.base).href : this.url);
      await this.loadGop(0);
      if (this.closed) return;
      this.onState("open", { attempt: 1 });
      this.onRecord(headerBytes.buffer.slice(headerBytes.byteOffset, headerBytes.byteOffset + headerBytes.byteLength));
      this.handOut(); // the first keyframe, at once
      this.setState(this.autoplay ? "playing" : "paused");
      this.prefetch();
      // the clock starts when the first frame is on screen (firstShown): the frames after it
      // must not go by while the GPU pipeline is still being built
    } catch (e) {
      this.fail(e);
    }
  }

  checkHeader(bytes, url) {
    let rec;
    try {
      rec = parseRecord(bytes).record;
    } catch (e) {
      throw new StaticError("damaged", url, `the stream header record is damaged: ${e.message}`);
    }
    const m = this.manifest;
    const hd = rec.kind === "header" ? rec.header : null;
    const diff = !hd ? "it is not a stream header" : ["views", "tile_width", "tile_height", "fps"].filter((k) => hd[k] !== m[k])
      .map((k) => `${k} ${hd[k]} vs ${m[k]}`).concat(hd.codec !== this.stream.codec ? [`codec ${hd.codec} vs ${this.stream.codec}`] : []).join(", ");
    if (diff) throw new StaticError("mismatch", url, `the recording does not match the manifest (${diff}): publish again`);
  }

  /** Hand the frame at the play head to the decoder and advance; false when it is not loaded yet. */
  handOut() {
    const e = this.gops.get(this.gop);
    if (!e || !e.records) return false;
    const rec = e.records[this.pos];
    this.stats.records++;
    this.lastIndex = rec.frameIndex;
    const audible = this.audible();
    if (audible) this.handAudio(rec.audio);
    this.onRecord(rec.bytes.buffer.slice(rec.bytes.byteOffset, rec.bytes.byteOffset + rec.bytes.byteLength));
    if (audible) this.handAudio(rec.after);
    this.pos++;
    if (this.pos >= e.records.length) {
      this.pos = 0;
      this.gop++;
      if (this.gop >= this.rows.length) {
        if (this.loop) this.gop = 0;
        else this.setState("ended");
      }
      this.prefetch();
    }
    this.publish();
    return true;
  }

  /** Whether the frames' sound is handed out now: playing at rate 1, with a sound track. */
  audible() {
    return !!(this.onAudio && this.stream.audio && this.state === "playing" && this.rate === 1);
  }

  handAudio(records) {
    for (const a of records) {
      this.stats.audio++;
      this.onAudio(a.buffer.slice(a.byteOffset, a.byteOffset + a.byteLength));
    }
  }

  /** The first frame is on screen (the session says so): playing starts from here. */
  firstShown() {
    if (this.shown) return;
    this.shown = true;
    this.due = performance.now();
    if (this.state === "playing") this.schedule();
  }

  schedule() {
    clearTimeout(this.timer);
    if (this.closed || this.state !== "playing" || !this.shown) return;
    const ms = 1000 / (Math.max(1e-3, this.manifest.fps) * this.rate);
    const now = performance.now();
    const due = (this.due ?? now) + ms;
    // After a stall of the page: a silent player does not race to catch up (it would only
    // flash the frames it missed); one with sound keeps to the sound's real-time clock (the
    // frames it missed go to the decoder at once), up to CATCH_UP_MS behind.
    this.due = Math.max(due, now - (this.audible() ? CATCH_UP_MS : ms));
    this.timer = setTimeout(() => this.tick(), Math.max(0, this.due - now));
  }

  async tick() {
    if (this.closed || this.state !== "playing") return;
    if (!this.handOut()) {
      // the GOP is still on its way: wait for it (the picture stays), then go on
      const g = this.gop;
      const seq = this.seq;
      try {
        await this.loadGop(g);
      } catch (err) {
        this.fail(err);
        return;
      }
      if (seq !== this.seq || this.state !== "playing") return;
      this.due = performance.now();
      this.handOut();
    }
    this.schedule();
  }

  setState(s) {
    this.state = s;
    if (s !== "playing") clearTimeout(this.timer);
    this.publish();
  }

  playbackState() {
    const m = this.manifest;
    return { state: this.state, frame_index: this.lastIndex, frame_count: m.frames, first_frame: m.first_frame ?? this.rows[0].frame,
      last_frame: m.last_frame ?? this.rows[this.rows.length - 1].last_frame, fps: m.fps, rate: this.rate, loop: this.loop };
  }

  publish() {
    this.onPlayback(this.playbackState());
  }

  // ---- controls ----------------------------------------------------------------------------------
  play() {
    if (this.failed) return this.playbackState();
    if (this.state === "ended") this.seekTo(this.rows[0].frame, false);
    this.due = performance.now();
    this.setState("playing");
    this.prefetch();
    this.schedule();
    return this.playbackState();
  }

  pause() {
    this.setState(this.state === "ended" ? "ended" : "paused");
    return this.playbackState();
  }

  toggle() {
    return this.state === "playing" ? this.pause() : this.play();
  }

  /** One frame forward (paused). */
  async step() {
    this.setState("paused");
    if (this.gop >= this.rows.length) return this.playbackState();
    if (!this.handOut()) {
      await this.loadGop(this.gop);
      this.handOut();
    }
    return this.playbackState();
  }

  /** Show frame `frame` (the GOP holding it is fetched, decoded from its keyframe up to it). */
  async seek(frame) {
    return this.seekTo(frame, true);
  }

  async seekTo(frame, keepState) {
    const f = Math.trunc(Number(frame));
    let g = this.rows.findIndex((r) => r.frame <= f && f <= r.last_frame);
    if (g < 0) g = f < this.rows[0].frame ? 0 : this.rows.length - 1;
    const seq = ++this.seq;
    this.stats.seeks++;
    const was = this.state === "ended" ? "paused" : this.state;
    clearTimeout(this.timer);
    this.gop = g;
    this.pos = 0;
    this.prefetch(); // aborts what the old play head wanted and is not needed now
    let records;
    try {
      records = await this.loadGop(g);
    } catch (err) {
      if (err && err.name === "AbortError") return this.playbackState();
      this.fail(err);
      throw err;
    }
    if (seq !== this.seq || this.closed) return this.playbackState(); // a later seek won
    let upto = records.findIndex((r) => r.frameIndex >= f);
    if (upto < 0) upto = records.length - 1;
    if (records[upto].frameIndex > f && upto > 0) upto--;
    this.onGap("seek");
    this.gop = g;
    this.pos = 0;
    for (let i = 0; i <= upto; i++) this.handOut(); // from the keyframe up to the frame (the decoder needs them all)
    this.state = keepState ? was : "paused";
    this.due = performance.now();
    this.publish();
    if (this.state === "playing") this.schedule();
    return this.playbackState();
  }

  setRate(rate) {
    this.rate = clampRate(rate);
    this.due = performance.now();
    if (this.state === "playing") this.schedule();
    this.publish();
    return this.playbackState();
  }

  setLoop(on) {
    this.loop = !!on;
    this.prefetch();
    this.publish();
    return this.playbackState();
  }

  /** The decoder must restart at a keyframe (a seek); set by the session. */
  onGap() {}

  fail(err) {
    if (err && err.name === "AbortError") return;
    if (this.failed || this.closed) return;
    this.failed = err;
    clearTimeout(this.timer);
    this.state = "paused";
    const why = err instanceof StaticError ? err.why : "error";
    const url = err instanceof StaticError ? err.url : this.url;
    console.error(`tele360: ${url}: ${why}: ${err && err.message ? err.message : err}`);
    this.onState("failed", { why, url, reason: err && err.message ? err.message : String(err), code: 0 });
    this.publish();
  }

  close() {
    this.closed = true;
    clearTimeout(this.timer);
    for (const e of this.gops.values()) if (!e.records) e.controller.abort();
    this.gops.clear();
    this.onState("closed", {});
  }
}

function clampRate(r) {
  const x = Number(r);
  return Number.isFinite(x) && x > 0 ? Math.min(MAX_RATE, x) : 1;
}
