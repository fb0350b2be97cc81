// WebRTC data-channel transport (docs/FORMAT.md section 5.2, server/routers/webrtc.py).
// Mirrors viewer_py/format/chunks.py (ChunkAssembler) and viewer_py/transport/webrtc_client.py.
//
// Signaling: an ordered, reliable data channel "tele360" is created, every ICE candidate is
// gathered (no trickle), and the offer is POSTed to /offer (?session=ID: the page's playback
// cursor; ?codec=CODEC: the rendition web/decode/renditions.js chose, as /ws/NAME?codec=;
// ?rung=N: the page's pinned ladder rung, web/app/config.js) as
//   {"sdp": ..., "type": "offer", "stream": ID, "decoded": bool}
// The answer {"sdp", "type": "answer"} carries the server's candidates. No STUN/TURN server
// is configured: nothing leaves the addresses the two ends have.
//
// The channel carries the same records as the WebSocket, split into chunks of at most
// 16 KiB, each with a 16-byte little-endian header
//   u32 record id, u16 chunk index, u16 chunk count, u32 total record length, u32 reserved (0)
// ChunkAssembler (mirroring viewer_py/format/chunks.py) puts them back together:
// a chunk of another record before the current one is complete discards the partial record
// (a whole record is lost, never half of one), and a record whose start was missed is skipped.
//
// The stream's sound (docs/AUDIO.md "WebRTC viewers"): with `onTrack` the offer also has a
// recvonly audio transceiver; the server then sends the sound as an RTP track (aiortc's
// Opus), handed to onTrack(track), and no audio records on the channel. Without it (or from
// a server that adds no track) the sound comes as audio records through onRecord.
//
//   const t = new WebRTCTransport({offerUrl, stream, codec, decoded, onRecord, onState, onTrack});
//   t.start(); t.setDecoded(true) /* reconnects */; t.close();
// The channel also carries the viewer's reports (web/app/report.js) to the server, as text messages.
// onState receives the same states as WsTransport ("connecting", "open", "retrying",
// "failed", "closed"), with the same reconnect policy (reconnect.js): a signaling refusal is
// the close code of the same meaning (OFFER_STATUS_CODES).

import { withCodec } from "../decode/renditions.js";
import { DEFAULT_MAX_PAYLOAD, ENVELOPE_SIZE } from "./records.js";
import { BACKOFF, closeAction, OFFER_STATUS_CODES, retryDelayMs } from "./reconnect.js";

export const CHUNK_HEADER_SIZE = 16; // chunks.py CHUNK_HEADER_SIZE
export const MAX_RECORD_BYTES = DEFAULT_MAX_PAYLOAD + ENVELOPE_SIZE; // chunks.py ChunkAssembler's limit: the largest record

export class ChunkError extends Error {
  constructor(message) {
    super(message);
    this.name = "ChunkError";
  }
}

export class ChunkAssembler {
  constructor(maxRecordBytes = MAX_RECORD_BYTES) {
    this.maxRecordBytes = maxRecordBytes;
    this.id = null;
    this.parts = [];
    this.count = 0;
    this.total = 0;
    this.have = 0;
    this.discarded = 0;
    this.records = 0;
  }

  /** One data-channel message (ArrayBuffer / typed array). Returns a complete record as an
   * ArrayBuffer, or null while a record is incomplete. Throws ChunkError on a bad chunk. */
  push(msg) {
    if (typeof msg === "string") throw new ChunkError(`data-channel message of ${msg.length} chars is not a chunk`);
    const u8 = msg instanceof Uint8Array ? msg : ArrayBuffer.isView(msg) ? new Uint8Array(msg.buffer, msg.byteOffset, msg.byteLength) : new Uint8Array(msg);
    if (u8.length < CHUNK_HEADER_SIZE) throw new ChunkError(`data-channel message of ${u8.length} bytes is not a chunk`);
    const dv = new DataView(u8.buffer, u8.byteOffset, u8.byteLength);
    const rid = dv.getUint32(0, true);
    const idx = dv.getUint16(4, true);
    const count = dv.getUint16(6, true);
    const total = dv.getUint32(8, true);
    const reserved = dv.getUint32(12, true);
    if (reserved !== 0 || count === 0 || idx >= count || total > this.maxRecordBytes) {
      throw new ChunkError(`bad chunk header (record ${rid}, chunk ${idx}/${count}, total ${total}, reserved ${reserved})`);
    }
    const body = u8.subarray(CHUNK_HEADER_SIZE);
    if (this.id !== null && (rid !== this.id || idx !== this.parts.length)) {
      this.discarded++;
      this.id = null;
    }
    if (this.id === null) {
      if (idx !== 0) return null; // the middle of a record whose start we missed
      this.id = rid;
      this.parts = [];
      this.count = count;
      this.total = total;
      this.have = 0;
    }
    if (count !== this.count || total !== this.total) {
      this.discarded++;
      this.id = null;
      return null;
    }
    this.parts.push(body);
    this.have += body.length;
    if (this.parts.length < this.count) {
      if (this.have >= this.total) {
        this.id = null;
        throw new ChunkError(`record ${rid}: chunks exceed the declared length ${total}`);
      }
      return null;
    }
    this.id = null;
    if (this.have !== this.total) throw new ChunkError(`record ${rid}: chunks hold ${this.have} bytes, the header says ${total}`);
    this.records++;
    const out = new Uint8Array(this.total);
    let o = 0;
    for (const p of this.parts) {
      out.set(p, o);
      o += p.length;
    }
    this.parts = [];
    return out.buffer;
  }
}

function waitIceComplete(pc, timeoutMs) {
  if (pc.iceGatheringState === "complete") return Promise.resolve();
  return new Promise((resolve) => {
    const done = () => {
      if (pc.iceGatheringState === "complete") {
        pc.removeEventListener("icegatheringstatechange", done);
        clearTimeout(t);
        resolve();
      }
    };
    const t = setTimeout(() => {
      pc.removeEventListener("icegatheringstatechange", done);
      resolve(); // use what was gathered
    }, timeoutMs);
    pc.addEventListener("icegatheringstatechange", done);
  });
}

export class WebRTCTransport {
  constructor({ offerUrl = "/offer", stream, codec = null, decoded = false, onRecord, onState = () => {}, onTrack = null, backoff = {} }) {
    this.kind = "webrtc";
    this.offerUrl = codec ? withCodec(offerUrl, codec) : offerUrl; // a rendition (null: the primary)
    this.stream = stream;
    this.decoded = decoded;
    this.onRecord = onRecord;
    this.onState = onState;
    this.onTrack = onTrack; // the sound as an RTP track (null: no audio transceiver, the sound as records)
    this.backoff = { ...BACKOFF, ...backoff }; // reconnect.js BACKOFF, entries replaced
    this.pc = null;
    this.channel = null;
    this.assembler = null;
    this.attempt = 0;
    this.timer = null;
    this.closed = false;
    this.generation = 0;
    this.stats = { messages: 0, bytes: 0, records: 0, discarded: 0, chunkErrors: 0, connects: 0, audioTracks: 0 };
  }

  start() {
    this.closed = false;
    this.connect();
  }

  setDecoded(decoded) {
    this.decoded = decoded;
    this.attempt = 0;
    this.teardown();
    if (!this.closed) this.connect();
  }

  /** A text message to the server on the data channel (the viewer's reports,
   * web/app/report.js; the server reads them as the WebSocket's); true when it went out. */
  sendText(text) {
    const ch = this.channel;
    if (!ch || ch.readyState !== "open") return false;
    try { ch.send(text); return true; } catch (_) { return false; }
  }

  close() {
    this.closed = true;
    clearTimeout(this.timer);
    this.teardown();
    this.onState("closed", {});
  }

  teardown() {
    this.generation++;
    clearTimeout(this.timer);
    if (this.channel) {
      this.channel.onopen = this.channel.onmessage = this.channel.onclose = null;
      try { this.channel.close(); } catch (_) { /* closed */ }
    }
    if (this.pc) {
      try { this.pc.close(); } catch (_) { /* closed */ }
    }
    this.pc = this.channel = null;
  }

  /** The connection failed or was refused: `code` a close code of reconnect.js CLOSE_CODES (a
   *  signaling refusal as OFFER_STATUS_CODES maps it), 0 (the connection broke) or another
   *  HTTP status (the server is gone): retried by the reconnect policy, or "failed". */
  retry(code, reason) {
    if (this.closed) return;
    const [why, retry] = closeAction(code);
    const gen = this.generation;
    this.teardown();
    if (retry === "final") {
      this.onState("failed", { code, reason, why });
      return;
    }
    const delay = retryDelayMs(this.attempt, retry, this.backoff);
    this.onState("retrying", { attempt: this.attempt, delayMs: delay, code, reason, why });
    this.timer = setTimeout(() => {
      if (!this.closed && this.generation === gen + 1) this.connect();
    }, delay);
  }

  async connect() {
    if (typeof RTCPeerConnection === "undefined") {
      this.onState("failed", { code: 0, reason: "this browser has no RTCPeerConnection", why: "no-webrtc" });
      return;
    }
    this.teardown();
    const gen = this.generation;
    this.attempt++;
    this.onState("connecting", { attempt: this.attempt, url: this.offerUrl });
    const pc = new RTCPeerConnection({ iceServers: [] });
    const channel = pc.createDataChannel("tele360", { ordered: true });
    channel.binaryType = "arraybuffer";
    if (this.onTrack) {
      pc.addTransceiver("audio", { direction: "recvonly" });
      pc.ontrack = (ev) => {
        if (gen !== this.generation || ev.track.kind !== "audio") return;
        this.stats.audioTracks++;
        this.onTrack(ev.track);
      };
    }
    this.pc = pc;
    this.channel = channel;
    this.assembler = new ChunkAssembler();
    let opened = false;
    channel.onopen = () => {
      if (gen !== this.generation) return;
      opened = true;
      this.stats.connects++;
      this.onState("open", { attempt: this.attempt });
    };
    channel.onmessage = (ev) => {
      if (gen !== this.generation) return;
      this.stats.messages++;
      this.stats.bytes += ev.data.byteLength || 0;
      let rec;
      try {
        rec = this.assembler.push(ev.data);
      } catch (e) {
        this.stats.chunkErrors++;
        console.warn("tele360 webrtc:", e.message);
        return;
      }
      this.stats.discarded = this.assembler.discarded;
      if (rec) {
        this.attempt = 0;
        this.stats.records++;
        this.onRecord(rec);
      }
    };
    channel.onclose = () => {
      if (gen !== this.generation || this.closed) return;
      this.retry(0, opened ? "data channel closed" : "data channel never opened");
    };
    pc.onconnectionstatechange = () => {
      if (gen !== this.generation || this.closed) return;
      if (pc.connectionState === "failed") this.retry(0, "peer connection failed");
    };
    try {
      await pc.setLocalDescription(await pc.createOffer());
      await waitIceComplete(pc, 3000);
      if (gen !== this.generation) return;
      const resp = await fetch(this.offerUrl, {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ sdp: pc.localDescription.sdp, type: pc.localDescription.type, stream: this.stream, decoded: this.decoded }),
      });
      if (gen !== this.generation) return;
      if (!resp.ok) {
        let detail = "";
        try { detail = (await resp.json()).detail || ""; } catch (_) { /* not JSON */ }
        if (resp.status === 400) {
          this.onState("failed", { code: 400, reason: detail, why: "bad-offer" });
          return;
        }
        const code = OFFER_STATUS_CODES[resp.status]; // 404 no stream, 406 no rendition, 503 busy, ...
        if (code) return this.retry(code, detail || (code === 4404 ? `no stream ${this.stream}` : `signaling answered ${resp.status}`));
        return this.retry(resp.status, detail || `signaling answered ${resp.status}`);
      }
      const answer = await resp.json();
      if (gen !== this.generation) return;
      await pc.setRemoteDescription(answer);
      // A channel that never opens (ICE cannot connect) is retried.
      setTimeout(() => {
        if (gen === this.generation && !opened && !this.closed) this.retry(0, "the data channel did not open within 10 s (ICE failed?)");
      }, 10000);
    } catch (e) {
      if (gen !== this.generation) return;
      this.retry(0, `signaling failed: ${e && e.message ? e.message : e}`);
    }
  }
}
