// Stream decoding core: records in, complete frames out (docs/FORMAT.md sections 3-5).
//
// Runs inside the decoder worker (decoder_worker.js) or, with ?worker=0, on the main
// thread (decoder.js picks). It parses every record (envelope, CRC-32, payload), and:
//
// - WebCodecs mode: one VideoDecoder per stream (MSB and LSB) configured from the header's
//   codec_strings. Before the first frame is accepted the codec is probed twice: with
//   VideoDecoder.isConfigSupported() and with a trial decode of the first keyframe (a
//   browser can claim support and still fail). Each chunk's timestamp is the frame index,
//   so the MSB and LSB VideoFrames are paired by timestamp. Planes are read with
//   VideoFrame.copyTo() into tightly packed buffers (no canvas, no colour conversion):
//   the Y plane of the MSB frame (gray or the luma of a 4:2:0/4:4:4 carrier) and all three
//   planes of the 4:4:4 LSB frame. Frames are closed as soon as they are copied.
// - server-decoded mode ('D' records): the body is inflated and checked (popcount), and
//   handed on as {count, maskBits, planes}; every 'D' record is a complete frame.
//
// Rules: a frame is emitted whole (both streams) or not at all. After a gap (a record
// dropped because decoding fell behind, a decoder error, a new header, a reconnect) the
// decoders wait for the next keyframe. A rung switch of a bitrate ladder (docs/FORMAT.md
// 5.3: the server sends the new rung's header right before a keyframe of that rung) is not a
// gap: the decoders keep their configuration (the rungs differ only in the LSB's QP, and the
// keyframe that follows restarts their state) and the frames of the old rung still inside
// them come out, so no frame is lost; from the keyframe on they decode exactly the new
// rung's own stream.
// A decoder failure (unsupported codec, failed trial decode, errors that recur after a
// recovery) emits {type: "fallback"}: the app then reconnects with ?decoded=1 and says so on
// screen.
//
// Messages emitted (emit(message, transferList)):
//   {type: "header", header, mode, rungSwitch}                rungSwitch: a ladder's rung changed
//   {type: "probe", ok: true, codec, msb, lsb, how}           WebCodecs accepted the codec
//   {type: "planes", meta, msb: Uint8Array, lsb: [Y, U, V]}   one complete WebCodecs frame
//   {type: "decoded", meta, count, maskBits, planes}          one server-decoded frame
//   {type: "gap", reason}                                     waiting for the next keyframe
//   {type: "fallback", reason, detail}                        switch to server-decoded
//   {type: "record-error", name, message}                     a record was refused (dropped)
//   {type: "stats", stats}
// meta = {frameIndex, keyframe, timestamp, ranges: Float32Array(8), cameras: Float32Array(9N),
//         rung}   rung: the extra.rung of the header the record came under (null: no ladder)

import { parseRecord, inflateDecoded, canvasSizes, RecordError } from "../transport/records.js";

// Decoding may fall this far behind before records are dropped (up to the next keyframe):
// the oldest frame in the decoders older than MAX_LAG_MS, or MAX_IN_FLIGHT frames in
// flight. A late joiner's burst (the server replays the current GOP) decodes within that
// lag on any machine that can keep up at all, so it is not dropped.
export const MAX_LAG_MS = 400;
export const MAX_IN_FLIGHT = 64;
export const MAX_BEHIND = 8; // server-decoded records being inflated
const TRIAL_TIMEOUT_MS = 8000;
const MSB_FORMATS = new Set(["I420", "I420A", "I422", "I422A", "I444", "I444A", "NV12"]);
const LSB_FORMATS = new Set(["I444", "I444A"]);

/** Byte sizes [w, h] of each plane of a VideoFrame format at width x height. */
export function planeDims(format, w, h) {
  const cw = Math.ceil(w / 2);
  const ch = Math.ceil(h / 2);
  switch (format) {
    case "I420": return [[w, h], [cw, ch], [cw, ch]];
    case "I420A": return [[w, h], [cw, ch], [cw, ch], [w, h]];
    case "I422": return [[w, h], [cw, h], [cw, h]];
    case "I422A": return [[w, h], [cw, h], [cw, h], [w, h]];
    case "I444": return [[w, h], [w, h], [w, h]];
    case "I444A": return [[w, h], [w, h], [w, h], [w, h]];
    case "NV12": return [[w, h], [2 * cw, ch]];
    default: return null;
  }
}

/** Copy a VideoFrame's planes tightly packed (stride = plane width) into one buffer.
 * Returns {buffer, planes: [Uint8Array...]} (views into buffer). */
export async function copyPlanes(frame) {
  const w = frame.visibleRect ? frame.visibleRect.width : frame.codedWidth;
  const h = frame.visibleRect ? frame.visibleRect.height : frame.codedHeight;
  const dims = planeDims(frame.format, w, h);
  if (!dims) throw new Error(`decoder returned pixel format ${frame.format}, expected 8-bit planar YUV`);
  const layout = [];
  let off = 0;
  for (const [pw, ph] of dims) {
    layout.push({ offset: off, stride: pw });
    off += pw * ph;
  }
  const buffer = new ArrayBuffer(off);
  await frame.copyTo(buffer, { layout });
  const planes = dims.map(([pw, ph], i) => new Uint8Array(buffer, layout[i].offset, pw * ph));
  return { buffer, planes, width: w, height: h };
}

function errText(e) {
  if (!e) return "unknown error";
  return e.name && e.message ? `${e.name}: ${e.message}` : String(e.message || e);
}

/** WebCodecs VideoDecoder configs {msb, lsb} for a stream header (or a rendition
 * descriptor of /api/streams: codec, codec_strings, views, tile_width, tile_height). */
export function decoderConfigsFor(h) {
  const cs = h.codec_strings || {};
  const sizes = canvasSizes(h);
  const base = { optimizeForLatency: true, hardwareAcceleration: "no-preference" };
  return {
    msb: { ...base, codec: cs.msb || "", codedWidth: sizes.msb.width, codedHeight: sizes.msb.height },
    lsb: { ...base, codec: cs.lsb || "", codedWidth: sizes.lsb.width, codedHeight: sizes.lsb.height },
  };
}

/** The rung of a ladder stream's header (extra.rung; null for a stream without a ladder). */
export function rungOf(h) {
  const r = h && h.extra ? h.extra.rung : undefined;
  return Number.isInteger(r) ? r : null;
}

/** `next` only moves a ladder stream to another rung of the same ladder (the server's rung
 * switch): same codec configuration, both headers with extra.ladder. */
export function isRungSwitch(prev, next, configKey) {
  if (!prev || !next || !prev.extra || !next.extra || !prev.extra.ladder || !next.extra.ladder) return false;
  return configKeyOf(prev) === configKey && configKeyOf(next) === configKey &&
    JSON.stringify(prev.extra.ladder) === JSON.stringify(next.extra.ladder);
}

/** What the VideoDecoders' configuration depends on: a header with another key needs new decoders. */
export function configKeyOf(h) {
  return JSON.stringify([h.codec, h.codec_strings, h.views, h.tile_width, h.tile_height, h.msb_pix_fmt, h.lsb_pix_fmt]);
}

/** Can this browser's WebCodecs decode both streams of ``h``? -> {ok: true, cfg} or
 * {ok: false, reason: "codec-missing", detail}. (isConfigSupported only: the core also
 * trial-decodes the first keyframe, since a browser can claim support and still fail.) */
export async function configSupported(h) {
  if (typeof VideoDecoder === "undefined") {
    return { ok: false, reason: "codec-missing", detail: "this browser has no WebCodecs VideoDecoder" };
  }
  const cfg = decoderConfigsFor(h);
  if (!cfg.msb.codec || !cfg.lsb.codec) {
    return { ok: false, reason: "codec-missing", detail: "the stream header carries no WebCodecs codec strings" };
  }
  for (const which of ["msb", "lsb"]) {
    let sup;
    try {
      sup = await VideoDecoder.isConfigSupported(cfg[which]);
    } catch (e) {
      return { ok: false, reason: "codec-missing", detail: `${which.toUpperCase()} codec ${cfg[which].codec}: ${errText(e)}` };
    }
    if (!sup || !sup.supported) {
      return { ok: false, reason: "codec-missing", detail: `WebCodecs cannot decode ${h.codec.toUpperCase()} (${cfg[which].codec}) in this browser` };
    }
  }
  return { ok: true, cfg };
}

export class StreamDecoderCore {
  /** emit(message, transfer) receives everything this core produces. */
  constructor(emit, { maxBehind = MAX_BEHIND, maxLagMs = MAX_LAG_MS, maxInFlight = MAX_IN_FLIGHT } = {}) {
    this.emit = emit;
    this.maxBehind = maxBehind;
    this.maxLagMs = maxLagMs;
    this.maxInFlight = maxInFlight;
    this.header = null;
    this.sizes = null;
    this.mode = null; // "webcodecs" | "server-decoded" (from the header)
    this.msbDec = null;
    this.lsbDec = null;
    this.configKey = "";
    this.probe = null; // null | "pending" | "trial" | "ok" | "failed"
    this.probePromise = null;
    this.trialTimer = null;
    this.waitKey = true;
    this.pending = new Map(); // frameIndex -> {meta, msb, lsb}
    this.queue = []; // records waiting while the probe runs
    this.decodedChain = Promise.resolve();
    this.decodedInFlight = 0;
    this.lastEmitted = -1;
    this.lastSubmitted = -1;
    this.recoveries = 0;
    this.failed = false;
    this.closed = false;
    this.stats = {
      records: 0, bytes: 0, frames: 0, decodedFrames: 0, emitted: 0,
      droppedBehind: 0, skippedUntilKey: 0, incompleteDropped: 0, recordErrors: 0,
      decoderErrors: 0, gaps: 0, lastDecodeMs: 0, rungSwitches: 0,
    };
    this.submitTimes = new Map();
  }

  // ---- input ---------------------------------------------------------------------------
  /** One record (ArrayBuffer or Uint8Array), as received from the transport. */
  push(data) {
    if (this.closed) return;
    const u8 = data instanceof Uint8Array ? data : new Uint8Array(data);
    this.stats.records++;
    this.stats.bytes += u8.length;
    let record;
    try {
      ({ record } = parseRecord(u8));
    } catch (e) {
      this.stats.recordErrors++;
      this.emit({ type: "record-error", name: e && e.name, message: errText(e) });
      // A lost frame record breaks the reference chain: wait for the next keyframe.
      if (!(e instanceof RecordError) || this.mode === "webcodecs") this.gap("a record was refused: " + errText(e));
      return;
    }
    if (record.kind === "header") return this.onHeader(record.header);
    if (record.kind === "audio") {
      // sound is not the picture decoder's: the page's audio player takes it (web/app/audio.js)
      this.stats.audioRecords = (this.stats.audioRecords || 0) + 1;
      return;
    }
    if (!this.header) {
      this.stats.skippedUntilKey++;
      return; // frames before any header cannot be interpreted
    }
    if (record.nViews !== this.header.views) {
      this.stats.recordErrors++;
      this.emit({ type: "record-error", name: "MalformedRecord",
        message: `frame ${record.frameIndex}: ${record.nViews} cameras, the stream has ${this.header.views} views` });
      return;
    }
    record.rung = rungOf(this.header); // the rung it belongs to (a switch may follow before it comes out)
    if (record.kind === "decoded") return this.onDecodedRecord(record);
    return this.onFrameRecord(record);
  }

  /** A transport gap (reconnect, lost message): wait for the next keyframe. */
  gap(reason) {
    this.stats.gaps++;
    this.waitKey = true;
    this.dropPending();
    this.emit({ type: "gap", reason });
  }

  close() {
    this.closed = true;
    this.dropPending();
    this.closeDecoders();
    clearTimeout(this.trialTimer);
  }

  // ---- header --------------------------------------------------------------------------
  onHeader(h) {
    const delivery = h.extra && h.extra.delivery === "decoded" ? "server-decoded" : "webcodecs";
    // the decoders (or the probe that makes them) carry on: pending, trial or ok, configured
    const carriesOn = this.probe === "pending" ||
      ((this.probe === "trial" || this.probe === "ok") && this.msbDec && this.msbDec.state === "configured");
    const rungSwitch = delivery === "webcodecs" && this.mode === "webcodecs" && carriesOn &&
      isRungSwitch(this.header, h, this.configKey);
    this.header = h;
    this.sizes = canvasSizes(h);
    this.mode = delivery;
    this.waitKey = true;
    if (rungSwitch) {
      // the frames of the old rung in the decoders (or queued for them) stay: they come out
      // as they would have
      this.stats.rungSwitches++;
      this.emit({ type: "header", header: h, mode: delivery, rungSwitch: true });
      return;
    }
    this.dropPending();
    this.queue = [];
    this.emit({ type: "header", header: h, mode: delivery, rungSwitch: false });
    if (delivery === "webcodecs") {
      const key = configKeyOf(h);
      if (key !== this.configKey || !this.msbDec || this.msbDec.state === "closed" || this.probe === "failed") {
        this.configKey = key;
        this.closeDecoders();
        this.startProbe();
      }
    } else {
      this.closeDecoders();
      this.configKey = "";
    }
  }

  decoderConfigs() {
    return decoderConfigsFor(this.header);
  }

  startProbe() {
    this.probe = "pending";
    const h = this.header;
    const p = configSupported(h).then((r) => {
      if (this.closed || p !== this.probePromise) return;
      if (!r.ok) return this.fail(r.reason, r.detail);
      try {
        this.createDecoders(r.cfg);
      } catch (e) {
        return this.fail("decoder-failed", `configure failed: ${errText(e)}`);
      }
      this.probe = "trial";
      const q = this.queue;
      this.queue = [];
      for (const rec of q) this.onFrameRecord(rec);
    });
    this.probePromise = p;
  }

  createDecoders(cfg) {
    const mk = (which) => {
      const dec = new VideoDecoder({
        output: (frame) => this.onOutput(which, frame, dec),
        error: (e) => this.onDecoderError(which, e, dec),
      });
      dec.configure(cfg[which]);
      return dec;
    };
    this.msbDec = mk("msb");
    this.lsbDec = mk("lsb");
  }

  closeDecoders() {
    for (const d of [this.msbDec, this.lsbDec]) {
      if (d && d.state !== "closed") {
        try { d.close(); } catch (_) { /* already closed */ }
      }
    }
    this.msbDec = this.lsbDec = null;
  }

  fail(reason, detail) {
    if (this.failed) return;
    this.failed = true;
    this.probe = "failed";
    clearTimeout(this.trialTimer);
    this.closeDecoders();
    this.dropPending();
    this.queue = [];
    this.emit({ type: "fallback", reason, detail });
  }

  // ---- WebCodecs path -------------------------------------------------------------------
  onFrameRecord(rec) {
    if (this.mode !== "webcodecs") {
      this.stats.recordErrors++;
      this.emit({ type: "record-error", name: "MalformedRecord", message: `frame record ${rec.frameIndex} on a server-decoded stream` });
      return;
    }
    if (this.failed) return;
    this.stats.frames++;
    if (this.probe === "pending") {
      // isConfigSupported is still running: keep the records from the first keyframe on.
      if (rec.keyframe) this.queue = [rec];
      else if (this.queue.length) this.queue.push(rec);
      else this.stats.skippedUntilKey++;
      if (this.queue.length > this.maxInFlight) {
        this.queue = [];
        this.stats.droppedBehind++;
      }
      return;
    }
    if (!this.msbDec || this.msbDec.state !== "configured" || !this.lsbDec || this.lsbDec.state !== "configured") {
      this.stats.skippedUntilKey++;
      return;
    }
    if (rec.frameIndex <= this.lastSubmitted) {
      // The frame index went backwards: a new run (a looping recording, a restarted producer).
      this.dropPending();
      if (!rec.keyframe) this.waitKey = true;
    }
    if (this.waitKey && !rec.keyframe) {
      this.stats.skippedUntilKey++;
      return;
    }
    const lag = this.lagMs();
    const behind = lag > this.maxLagMs || this.pending.size >= this.maxInFlight;
    if (!rec.keyframe && behind) {
      // Falling behind: drop whole frames up to the next keyframe (a P-frame needs its
      // reference). Frames already in the decoders are still good and still come out.
      this.stats.droppedBehind++;
      this.waitKey = true;
      this.stats.gaps++;
      this.emit({ type: "gap", reason: `decoding fell behind by ${Math.round(lag)} ms (${this.pending.size} frames)` });
      return;
    }
    if (rec.keyframe && behind && this.probe === "ok") {
      // Still behind at a keyframe: discard the queued work and start again from here.
      this.stats.droppedBehind += this.pending.size;
      this.resetDecoders();
    }
    this.waitKey = false;
    this.lastSubmitted = rec.frameIndex;
    const meta = { frameIndex: rec.frameIndex, keyframe: rec.keyframe, timestamp: rec.timestamp, ranges: rec.ranges,
      cameras: rec.cameras, rung: rec.rung ?? null };
    this.pending.set(rec.frameIndex, { meta, msb: null, lsb: null });
    this.submitTimes.set(rec.frameIndex, performance.now());
    const type = rec.keyframe ? "key" : "delta";
    try {
      // EncodedVideoChunk copies the bytes, so the record's buffer may be released after this
      this.msbDec.decode(new EncodedVideoChunk({ type, timestamp: rec.frameIndex, data: rec.msb }));
      this.lsbDec.decode(new EncodedVideoChunk({ type, timestamp: rec.frameIndex, data: rec.lsb }));
    } catch (e) {
      this.onDecoderError("decode", e, null);
      return;
    }
    if (this.probe === "trial" && !this.trialTimer) {
      this.trialTimer = setTimeout(() => {
        if (this.probe === "trial") this.fail("decoder-failed", `the trial decode of the first keyframe gave no picture within ${TRIAL_TIMEOUT_MS / 1000} s`);
      }, TRIAL_TIMEOUT_MS);
    }
  }

  resetDecoders() {
    this.dropPending();
    try {
      const cfg = this.decoderConfigs();
      this.msbDec.reset();
      this.lsbDec.reset();
      this.msbDec.configure(cfg.msb);
      this.lsbDec.configure(cfg.lsb);
    } catch (e) {
      this.onDecoderError("reset", e, null);
    }
  }

  onDecoderError(which, e, dec) {
    if (dec && dec !== this.msbDec && dec !== this.lsbDec) return; // an old decoder
    this.stats.decoderErrors++;
    const detail = `${which.toUpperCase()} decoder: ${errText(e)}`;
    if (this.probe !== "ok" || this.recoveries >= 1) {
      // The trial decode failed, or the decoder fails again after a recovery: let the server decode.
      return this.fail("decoder-failed", detail);
    }
    this.recoveries++;
    this.closeDecoders();
    this.gap(`decoder error (${detail}); waiting for the next keyframe`);
    try {
      this.createDecoders(this.decoderConfigs());
    } catch (err) {
      this.fail("decoder-failed", `re-creating the decoder failed: ${errText(err)}`);
    }
  }

  onOutput(which, frame, dec) {
    if (dec !== this.msbDec && dec !== this.lsbDec) {
      frame.close();
      return;
    }
    const index = frame.timestamp;
    const entry = this.pending.get(index);
    if (!entry) {
      frame.close(); // dropped meanwhile
      return;
    }
    const expect = this.sizes[which];
    const fmt = frame.format;
    const okFormat = which === "msb" ? MSB_FORMATS.has(fmt) : LSB_FORMATS.has(fmt);
    const w = frame.visibleRect ? frame.visibleRect.width : frame.codedWidth;
    const h = frame.visibleRect ? frame.visibleRect.height : frame.codedHeight;
    if (!okFormat || w !== expect.width || h !== expect.height) {
      frame.close();
      const why = !okFormat
        ? `${which.toUpperCase()} frames come out as ${fmt === null ? "an opaque (non-readable) format" : fmt}, not ${which === "msb" ? "8-bit YUV" : "8-bit 4:4:4 (I444)"}`
        : `${which.toUpperCase()} frame is ${w}x${h}, the header says ${expect.width}x${expect.height}`;
      return this.fail("decoder-failed", why);
    }
    entry[which] = "copying";
    copyPlanes(frame).then((res) => {
      frame.close();
      if (this.pending.get(index) !== entry) return;
      entry[which] = res;
      this.flushReady();
    }, (e) => {
      frame.close();
      this.fail("decoder-failed", `VideoFrame.copyTo failed: ${errText(e)}`);
    });
  }

  /** Emit the complete frames at the front of the pending queue, in order. A frame one of
   * whose halves can no longer come (its decoder already returned a later frame) is
   * dropped whole. */
  flushReady() {
    const done = (x) => x !== null && x !== "copying";
    const entries = [...this.pending.entries()];
    for (let i = 0; i < entries.length; i++) {
      const [k, e] = entries[i];
      if (done(e.msb) && done(e.lsb)) {
        this.pending.delete(k);
        this.complete(k, e);
        continue;
      }
      const laterHas = (which) => entries.slice(i + 1).some(([, x]) => x[which] !== null);
      if ((e.msb === null && laterHas("msb")) || (e.lsb === null && laterHas("lsb"))) {
        this.pending.delete(k);
        this.submitTimes.delete(k);
        this.stats.incompleteDropped++;
        continue;
      }
      break;
    }
  }

  complete(index, entry) {
    if (this.probe === "trial") {
      this.probe = "ok";
      clearTimeout(this.trialTimer);
      this.trialTimer = null;
      this.emit({ type: "probe", ok: true, codec: this.header.codec, msb: this.header.codec_strings.msb, lsb: this.header.codec_strings.lsb, how: "isConfigSupported + trial decode" });
    }
    const t0 = this.submitTimes.get(index);
    this.submitTimes.delete(index);
    if (t0 !== undefined) this.stats.lastDecodeMs = performance.now() - t0;
    const msbPlane = entry.msb.planes[0];
    const lsb = entry.lsb.planes.slice(0, 3);
    this.lastEmitted = index;
    this.stats.emitted++;
    const transfer = [entry.msb.buffer, entry.lsb.buffer];
    this.emit({ type: "planes", meta: entry.meta, msb: msbPlane, lsb, stats: { ...this.stats } }, transfer);
  }

  /** Age of the oldest frame submitted to the decoders and not yet out, in ms. */
  lagMs() {
    for (const t of this.submitTimes.values()) return performance.now() - t;
    return 0;
  }

  dropPending() {
    this.stats.incompleteDropped += this.pending.size;
    this.pending.clear();
    this.submitTimes.clear();
  }

  // ---- server-decoded path -------------------------------------------------------------
  onDecodedRecord(rec) {
    if (this.mode !== "server-decoded") {
      this.stats.recordErrors++;
      this.emit({ type: "record-error", name: "MalformedRecord", message: `decoded record ${rec.frameIndex} on a WebCodecs stream` });
      return;
    }
    this.stats.frames++;
    // Every 'D' record is a complete frame (no references), so frames can be dropped one by one.
    if (this.decodedInFlight >= this.maxBehind) {
      this.stats.droppedBehind++;
      return;
    }
    this.decodedInFlight++;
    const header = this.header;
    const t0 = performance.now();
    const work = inflateDecoded(rec);
    this.decodedChain = this.decodedChain.then(() => work).then((r) => {
      this.decodedInFlight--;
      if (this.closed || header !== this.header) return;
      const n = header.views * header.tile_width * header.tile_height;
      if (r.maskBits.length !== Math.ceil(n / 8)) {
        this.stats.recordErrors++;
        this.emit({ type: "record-error", name: "MalformedRecord", message: `decoded frame ${r.frameIndex}: mask of ${r.maskBits.length} bytes, the stream needs ${Math.ceil(n / 8)}` });
        return;
      }
      this.stats.decodedFrames++;
      this.stats.emitted++;
      this.stats.lastDecodeMs = performance.now() - t0;
      this.lastEmitted = r.frameIndex;
      // own copies so the buffers can be transferred
      const maskBits = r.maskBits.slice();
      const planes = r.planes.slice();
      const meta = { frameIndex: r.frameIndex, keyframe: r.keyframe, timestamp: r.timestamp, ranges: r.ranges,
        cameras: r.cameras, rung: rec.rung ?? null };
      this.emit({ type: "decoded", meta, count: r.count, maskBits, planes, stats: { ...this.stats } }, [maskBits.buffer, planes.buffer]);
    }, (e) => {
      this.decodedInFlight--;
      this.stats.recordErrors++;
      this.emit({ type: "record-error", name: e && e.name, message: errText(e) });
    });
  }
}
