// Stream header and frame records: the browser's parser (docs/FORMAT.md section 5).
//
// Mirrors viewer_py/format/records.py: the same envelope, CRC-32 check, header JSON rules,
// frame ('F') and server-decoded ('D') payloads, and the same typed errors
// (RecordError subclasses), so a record refused by one parser is refused by the other.
//
//   offset size
//   0      4    magic "T360"
//   4      1    kind: 0x48 'H' stream header, 0x46 'F' frame, 0x44 'D' server-decoded frame
//   5      1    format version (1)
//   6      2    reserved, 0
//   8      4    payload length (little-endian)
//   12     4    CRC-32 (IEEE, as zlib.crc32) of the payload
//   16     n    payload
//
// parseRecord() is synchronous; a 'D' record comes back with its body still compressed
// (`needsInflate`): call inflateDecoded() (async, DecompressionStream) or use
// parseRecordAsync(), which does both.

export const MAGIC = 0x30363354; // "T360" read as a little-endian u32
export const FORMAT_VERSION = 1;
export const KIND_HEADER = 0x48;
export const KIND_FRAME = 0x46;
export const KIND_DECODED = 0x44;
export const KIND_AUDIO = 0x41; // one Opus packet on the frames' capture clock (docs/FORMAT.md 5.4)
export const AUDIO_FIXED_SIZE = 24;
export const AUDIO_SAMPLE_RATE = 48000;
export const MAX_AUDIO_CHANNELS = 2;
export const MAX_AUDIO_SAMPLES = 5760;
export const MAX_AUDIO_PACKET = 8 * 1275;
export const ENVELOPE_SIZE = 16;
export const FRAME_FIXED_SIZE = 52;
export const FLAG_KEYFRAME = 1;
export const DEFAULT_MAX_PAYLOAD = 64 * 1024 * 1024;
export const MAX_VIEWS = 64;
export const DECODED_PLANES = 17;
export const DECODED_SUB_SIZE = 12;
export const MAX_DECODED_BODY = 512 * 1024 * 1024;

export class RecordError extends Error {
  constructor(message) {
    super(message);
    this.name = this.constructor.name;
  }
}
/** The bytes end before the record does (a torn tail or a short read). */
export class TruncatedRecord extends RecordError {}
/** Bad magic or checksum mismatch. */
export class CorruptRecord extends RecordError {}
/** Written by a format version this reader does not know. */
export class UnsupportedVersion extends RecordError {}
/** The declared payload length exceeds the limit (checked before reading the payload). */
export class RecordTooLarge extends RecordError {}
/** The envelope is sound but the payload does not parse. */
export class MalformedRecord extends RecordError {}

// ---- CRC-32 (IEEE 802.3, reflected, poly 0xEDB88320), the same as zlib.crc32 -----------
let CRC_TABLES = null;

function crcTables() {
  if (CRC_TABLES) return CRC_TABLES;
  // slicing-by-8 tables: ~8x faster than the byte-at-a-time loop on large payloads
  const t = new Uint32Array(8 * 256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    t[n] = c >>> 0;
  }
  for (let n = 0; n < 256; n++) {
    let c = t[n];
    for (let s = 1; s < 8; s++) {
      c = t[c & 0xff] ^ (c >>> 8);
      t[s * 256 + n] = c >>> 0;
    }
  }
  CRC_TABLES = t;
  return t;
}

/** CRC-32 of a Uint8Array, as an unsigned 32-bit number (zlib.crc32 semantics). */
export function crc32(bytes, crc = 0) {
  const t = crcTables();
  let c = ~crc >>> 0;
  let i = 0;
  const n = bytes.length;
  const end8 = n - (n % 8);
  for (; i < end8; i += 8) {
    const a = (bytes[i] | (bytes[i + 1] << 8) | (bytes[i + 2] << 16) | (bytes[i + 3] << 24)) ^ c;
    c = t[7 * 256 + (a & 0xff)] ^ t[6 * 256 + ((a >>> 8) & 0xff)] ^
        t[5 * 256 + ((a >>> 16) & 0xff)] ^ t[4 * 256 + (a >>> 24)] ^
        t[3 * 256 + bytes[i + 4]] ^ t[2 * 256 + bytes[i + 5]] ^
        t[256 + bytes[i + 6]] ^ t[bytes[i + 7]];
  }
  for (; i < n; i++) c = t[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  return ~c >>> 0;
}

function asBytes(buf) {
  if (buf instanceof Uint8Array) return buf;
  if (buf instanceof ArrayBuffer) return new Uint8Array(buf);
  if (ArrayBuffer.isView(buf)) return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
  throw new TypeError("expected an ArrayBuffer or a typed array");
}

function view(u8) {
  return new DataView(u8.buffer, u8.byteOffset, u8.byteLength);
}

function hex2(v) {
  return v.toString(16).padStart(2, "0");
}

/** Check the 16-byte envelope; return {kind, length, crc}. Throws RecordError. */
export function parseEnvelopeHeader(buf, maxPayload = DEFAULT_MAX_PAYLOAD) {
  const u8 = asBytes(buf);
  if (u8.length < ENVELOPE_SIZE) {
    throw new TruncatedRecord(`record envelope needs ${ENVELOPE_SIZE} bytes, got ${u8.length}`);
  }
  const dv = view(u8);
  const magic = dv.getUint32(0, true);
  if (magic !== MAGIC) {
    const shown = Array.from(u8.subarray(0, 4), (b) => (b >= 32 && b < 127 ? String.fromCharCode(b) : `\\x${hex2(b)}`)).join("");
    throw new CorruptRecord(`bad magic '${shown}' (expected 'T360'): not a tele360 record`);
  }
  const kind = u8[4];
  const version = u8[5];
  const reserved = dv.getUint16(6, true);
  const length = dv.getUint32(8, true);
  const crc = dv.getUint32(12, true);
  if (version !== FORMAT_VERSION) {
    throw new UnsupportedVersion(`record format version ${version}; this reader knows ${FORMAT_VERSION} (reload the page or upgrade tele360)`);
  }
  if (kind !== KIND_HEADER && kind !== KIND_FRAME && kind !== KIND_DECODED && kind !== KIND_AUDIO) {
    throw new MalformedRecord(`unknown record kind 0x${hex2(kind)}`);
  }
  if (reserved !== 0) throw new MalformedRecord(`reserved envelope field is ${reserved}, expected 0`);
  if (length > maxPayload) {
    throw new RecordTooLarge(`record payload of ${length} bytes exceeds the limit of ${maxPayload} bytes`);
  }
  return { kind, length, crc };
}

// ---- stream header ----------------------------------------------------------------------
// StreamHeader's defaults in records.py (tests/test_mirrors.py checks them)
export const HEADER_DEFAULTS = {
  gop: 30,
  fold: true,
  range_mode: "keyframe",
  lsb_qp: 28,
  encoder: "",
  msb_pix_fmt: "gray",
  lsb_pix_fmt: "yuv444p",
  codec_strings: {},
  profile: "",
  format_version: FORMAT_VERSION,
  extra: {},
};
export const HEADER_REQUIRED = ["codec", "views", "tile_width", "tile_height", "fps"];
export const MAX_GOP = 1000;
export const MAX_HEADER_PAYLOAD = 64 * 1024;
export const MAX_JSON_DEPTH = 16;
// One row per header field: [kind, ...limits], the same table as HEADER_FIELDS in
// viewer_py/format/records.py (a new field is one line in each).
export const HEADER_FIELDS = {
  codec: ["enum", ["hevc", "vp9", "av1"]],
  views: ["int", 1, MAX_VIEWS],
  tile_width: ["int", 1, 4096],
  tile_height: ["int", 1, 4096],
  fps: ["num", 0.1, 240],
  gop: ["int", 1, MAX_GOP],
  fold: ["bool"],
  range_mode: ["enum", ["keyframe", "frame"]],
  lsb_qp: ["int", 0, 63],
  encoder: ["str", 64],
  msb_pix_fmt: ["str", 32],
  lsb_pix_fmt: ["str", 32],
  codec_strings: ["strmap", 16, 128],
  profile: ["str", 64],
  extra: ["object"],
};

const isObject = (v) => v !== null && typeof v === "object" && !Array.isArray(v);

/** One HEADER_FIELDS row; throws MalformedRecord naming the field. */
export function checkField(name, v, spec) {
  const bad = (what) => {
    let shown = JSON.stringify(v);
    if (shown !== undefined && shown.length > 60) shown = shown.slice(0, 60) + "...";
    throw new MalformedRecord(`stream header: ${name} must be ${what}, got ${shown}`);
  };
  const [kind, a, b] = spec;
  if (kind === "int") {
    if (typeof v !== "number" || !Number.isInteger(v) || v < a || v > b) bad(`an integer in ${a}..${b}`);
  } else if (kind === "num") {
    if (typeof v !== "number" || !(v >= a && v <= b)) bad(`a number in [${a}, ${b}]`);
  } else if (kind === "enum") {
    if (typeof v !== "string" || !a.includes(v)) bad(`one of ${a.join(", ")}`);
  } else if (kind === "str") {
    if (typeof v !== "string" || v.length > a) bad(`a string of at most ${a} characters`);
  } else if (kind === "bool") {
    if (typeof v !== "boolean") bad("true or false");
  } else if (kind === "strmap") {
    const ok = isObject(v) && Object.keys(v).length <= a &&
      Object.entries(v).every(([k, x]) => typeof x === "string" && k.length <= b && x.length <= b);
    if (!ok) bad(`an object of at most ${a} string values of at most ${b} characters`);
  } else if (kind === "object") {
    if (!isObject(v)) bad("a JSON object");
  }
  return v;
}

/** Nesting <= MAX_JSON_DEPTH and every number finite (as records.py's _check_json_shape). */
function checkJsonShape(v, depth = 0) {
  if (depth > MAX_JSON_DEPTH) throw new MalformedRecord(`stream header: JSON nested deeper than ${MAX_JSON_DEPTH} levels`);
  if (v !== null && typeof v === "object") {
    for (const x of Object.values(v)) checkJsonShape(x, depth + 1);
  } else if (typeof v === "number" && !Number.isFinite(v)) {
    throw new MalformedRecord("stream header: a number is not a finite double");
  }
}

/** Validate a parsed header JSON object like StreamHeader.from_json + check(); returns a
 * new object with defaults filled in (unknown keys are kept but ignored). */
export function checkHeader(d) {
  if (!isObject(d) || d.format !== "tele360") {
    throw new MalformedRecord("stream header: not a tele360 header (missing 'format': 'tele360')");
  }
  for (const k of HEADER_REQUIRED) if (!(k in d)) throw new MalformedRecord(`stream header: missing required key '${k}'`);
  checkJsonShape(d);
  const h = { ...HEADER_DEFAULTS, ...d };
  if (typeof h.format_version !== "number" || !Number.isInteger(h.format_version)) {
    throw new MalformedRecord(`stream header: format_version must be an integer, got ${JSON.stringify(h.format_version)}`);
  }
  if (h.format_version !== FORMAT_VERSION) {
    throw new UnsupportedVersion(`stream header: format version ${h.format_version}, this reader knows ${FORMAT_VERSION}`);
  }
  for (const [name, spec] of Object.entries(HEADER_FIELDS)) checkField(name, h[name], spec);
  return h;
}

// ---- frame prefix shared by 'F' and 'D' payloads ---------------------------------------
function parseFramePrefix(p) {
  if (p.length < FRAME_FIXED_SIZE) {
    throw new MalformedRecord(`frame payload of ${p.length} bytes is shorter than its fixed part (${FRAME_FIXED_SIZE})`);
  }
  const dv = view(p);
  const frameIndex = dv.getUint32(0, true);
  const flags = dv.getUint32(4, true);
  const timestamp = dv.getFloat64(8, true);
  const n = dv.getUint16(16, true);
  if (n < 1 || n > MAX_VIEWS) throw new MalformedRecord(`frame ${frameIndex}: view count ${n} outside 1..${MAX_VIEWS}`);
  if (flags & ~FLAG_KEYFRAME) throw new MalformedRecord(`frame ${frameIndex}: unknown flags 0x${(flags >>> 0).toString(16)}`);
  const reserved = dv.getUint16(18, true);
  if (reserved !== 0) throw new MalformedRecord(`frame ${frameIndex}: reserved field is ${reserved}, expected 0`);
  let off = FRAME_FIXED_SIZE;
  const camBytes = 36 * n;
  if (p.length < off + camBytes + 8) throw new MalformedRecord(`frame ${frameIndex}: payload too short for ${n} cameras`);
  const ranges = new Float32Array(8);
  for (let i = 0; i < 8; i++) ranges[i] = dv.getFloat32(20 + 4 * i, true);
  const cameras = new Float32Array(9 * n);
  for (let i = 0; i < 9 * n; i++) cameras[i] = dv.getFloat32(off + 4 * i, true);
  off += camBytes;
  const finite = (a) => a.every((v) => Number.isFinite(v));
  if (!(finite(ranges) && finite(cameras) && Number.isFinite(timestamp))) {
    throw new MalformedRecord(`frame ${frameIndex}: NaN or Inf in ranges, cameras or timestamp`);
  }
  if (ranges[3] <= ranges[0] || ranges[4] <= ranges[1] || ranges[5] <= ranges[2] || ranges[7] <= ranges[6]) {
    throw new MalformedRecord(`frame ${frameIndex}: quantization ranges are empty or inverted: [${Array.from(ranges).join(", ")}]`);
  }
  return { frameIndex, keyframe: (flags & FLAG_KEYFRAME) !== 0, timestamp, nViews: n, ranges, cameras, off };
}

function parseFramePayload(p) {
  const pre = parseFramePrefix(p);
  const dv = view(p);
  let off = pre.off;
  const msbLen = dv.getUint32(off, true);
  const lsbLen = dv.getUint32(off + 4, true);
  off += 8;
  if (off + msbLen + lsbLen !== p.length) {
    throw new MalformedRecord(
      `frame ${pre.frameIndex}: access-unit lengths ${msbLen} + ${lsbLen} do not match the payload (${p.length - off} bytes left)`);
  }
  return {
    kind: "frame",
    frameIndex: pre.frameIndex,
    keyframe: pre.keyframe,
    timestamp: pre.timestamp,
    nViews: pre.nViews,
    ranges: pre.ranges,
    cameras: pre.cameras,
    msb: p.subarray(off, off + msbLen),
    lsb: p.subarray(off + msbLen),
  };
}

/** An audio record's payload (docs/FORMAT.md 5.4): {kind: "audio", packetIndex, timestamp
 * (capture clock, seconds, as frames'), channels, samples (at 48 kHz), packet (Opus bytes)}. */
function parseAudioPayload(p) {
  if (p.length < AUDIO_FIXED_SIZE) {
    throw new MalformedRecord(`audio payload of ${p.length} bytes is shorter than its fixed part (${AUDIO_FIXED_SIZE})`);
  }
  const dv = view(p);
  const packetIndex = dv.getUint32(0, true);
  const flags = dv.getUint32(4, true);
  const timestamp = dv.getFloat64(8, true);
  const channels = dv.getUint16(16, true);
  const reserved = dv.getUint16(18, true);
  const samples = dv.getUint32(20, true);
  const n = p.length - AUDIO_FIXED_SIZE;
  if (flags || reserved) throw new MalformedRecord(`audio packet ${packetIndex}: flags 0x${flags.toString(16)} and reserved ${reserved} must be 0`);
  if (!Number.isFinite(timestamp)) throw new MalformedRecord(`audio packet ${packetIndex}: timestamp ${timestamp} is not finite`);
  if (channels < 1 || channels > MAX_AUDIO_CHANNELS) throw new MalformedRecord(`audio packet ${packetIndex}: ${channels} channels, outside 1..${MAX_AUDIO_CHANNELS}`);
  if (samples < 1 || samples > MAX_AUDIO_SAMPLES) throw new MalformedRecord(`audio packet ${packetIndex}: ${samples} samples, outside 1..${MAX_AUDIO_SAMPLES} (120 ms)`);
  if (n < 1 || n > MAX_AUDIO_PACKET) throw new MalformedRecord(`audio packet ${packetIndex}: ${n} bytes of Opus, outside 1..${MAX_AUDIO_PACKET}`);
  return { kind: "audio", packetIndex, timestamp, channels, samples, packet: p.subarray(AUDIO_FIXED_SIZE) };
}

function parseDecodedPayload(p) {
  const pre = parseFramePrefix(p);
  const dv = view(p);
  let off = pre.off;
  if (p.length < off + DECODED_SUB_SIZE) throw new MalformedRecord(`decoded frame ${pre.frameIndex}: payload too short`);
  const count = dv.getUint32(off, true);
  const compression = dv.getUint32(off + 4, true);
  const bodyLen = dv.getUint32(off + 8, true);
  off += DECODED_SUB_SIZE;
  if (off + bodyLen !== p.length) {
    throw new MalformedRecord(`decoded frame ${pre.frameIndex}: body length ${bodyLen} does not match the payload`);
  }
  if (compression !== 0 && compression !== 1) {
    throw new MalformedRecord(`decoded frame ${pre.frameIndex}: unknown compression ${compression}`);
  }
  const rec = {
    kind: "decoded",
    frameIndex: pre.frameIndex,
    keyframe: pre.keyframe,
    timestamp: pre.timestamp,
    nViews: pre.nViews,
    ranges: pre.ranges,
    cameras: pre.cameras,
    count,
    compression,
    body: p.subarray(off),
    needsInflate: compression === 1,
    maskBits: null,
    planes: null,
  };
  if (compression === 0) splitDecodedBody(rec, rec.body);
  return rec;
}

function popcount8(u8) {
  let total = 0;
  const n = u8.length;
  let i = 0;
  if ((u8.byteOffset & 3) === 0) {
    const words = new Uint32Array(u8.buffer, u8.byteOffset, n >>> 2);
    for (let k = 0; k < words.length; k++) {
      let v = words[k];
      v = v - ((v >>> 1) & 0x55555555);
      v = (v & 0x33333333) + ((v >>> 2) & 0x33333333);
      total += (((v + (v >>> 4)) & 0x0f0f0f0f) * 0x01010101) >>> 24;
    }
    i = words.length * 4;
  }
  for (; i < n; i++) {
    let v = u8[i];
    while (v) {
      total += v & 1;
      v >>>= 1;
    }
  }
  return total;
}

function splitDecodedBody(rec, body) {
  const planesLen = DECODED_PLANES * rec.count;
  const maskLen = body.length - planesLen;
  if (maskLen < 0) {
    throw new MalformedRecord(`decoded frame ${rec.frameIndex}: body of ${body.length} bytes cannot hold ${rec.count} Gaussians`);
  }
  const maskBits = body.subarray(0, maskLen);
  if (popcount8(maskBits) !== rec.count) {
    throw new MalformedRecord(`decoded frame ${rec.frameIndex}: mask has a different number of set bits than the count ${rec.count}`);
  }
  rec.maskBits = maskBits;
  rec.planes = body.subarray(maskLen);
  rec.needsInflate = false;
  return rec;
}

/** Inflate a 'D' record's zlib body (RFC 1950) with DecompressionStream("deflate"), capped at
 * MAX_DECODED_BODY, then split it into maskBits and planes (checking the popcount). */
export async function inflateDecoded(rec, maxBody = MAX_DECODED_BODY) {
  if (!rec.needsInflate) return rec;
  let out;
  try {
    const ds = new DecompressionStream("deflate");
    const writer = ds.writable.getWriter();
    writer.write(rec.body).catch(() => {});
    writer.close().catch(() => {});
    const reader = ds.readable.getReader();
    const chunks = [];
    let total = 0;
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      total += value.length;
      if (total > maxBody) {
        reader.cancel().catch(() => {});
        throw new MalformedRecord(`decoded frame ${rec.frameIndex}: body inflates beyond ${maxBody} bytes`);
      }
      chunks.push(value);
    }
    out = new Uint8Array(total);
    let o = 0;
    for (const c of chunks) {
      out.set(c, o);
      o += c.length;
    }
  } catch (e) {
    if (e instanceof RecordError) throw e;
    throw new MalformedRecord(`decoded frame ${rec.frameIndex}: body does not inflate: ${e && e.message ? e.message : e}`);
  }
  return splitDecodedBody(rec, out);
}

/**
 * Parse one record at the start of `buf`. Returns {record, consumed}.
 * record.kind: "header" ({header}), "frame" ({frameIndex, keyframe, timestamp, nViews, ranges
 * Float32Array(8), cameras Float32Array(9N), msb, lsb Uint8Array views into buf}) or
 * "decoded" (the same metadata plus {count, compression, maskBits, planes, needsInflate}) or
 * "audio" ({packetIndex, timestamp, channels, samples, packet}; a picture decoder skips it).
 */
export function parseRecord(buf, { maxPayload = DEFAULT_MAX_PAYLOAD } = {}) {
  const u8 = asBytes(buf);
  const { kind, length, crc } = parseEnvelopeHeader(u8, maxPayload);
  const end = ENVELOPE_SIZE + length;
  if (u8.length < end) {
    throw new TruncatedRecord(`record payload declares ${length} bytes, only ${u8.length - ENVELOPE_SIZE} present`);
  }
  const payload = u8.subarray(ENVELOPE_SIZE, end);
  if (crc32(payload) !== crc) throw new CorruptRecord("record checksum mismatch: the payload was damaged");
  let record;
  if (kind === KIND_HEADER) {
    if (payload.length > MAX_HEADER_PAYLOAD) {
      throw new MalformedRecord(`stream header of ${payload.length} bytes exceeds ${MAX_HEADER_PAYLOAD} bytes`);
    }
    let d;
    try {
      d = JSON.parse(new TextDecoder("utf-8", { fatal: true }).decode(payload));
    } catch (e) {
      throw new MalformedRecord(`stream header is not valid UTF-8 JSON: ${e.message}`);
    }
    record = { kind: "header", header: checkHeader(d) };
  } else if (kind === KIND_DECODED) {
    record = parseDecodedPayload(payload);
  } else if (kind === KIND_AUDIO) {
    record = parseAudioPayload(payload);
  } else {
    record = parseFramePayload(payload);
  }
  return { record, consumed: end };
}

/** parseRecord + inflateDecoded: the record, fully parsed. */
export async function parseRecordAsync(buf, opts = {}) {
  const { record, consumed } = parseRecord(buf, opts);
  if (record.kind === "decoded") await inflateDecoded(record);
  return { record, consumed };
}

/** Parse a concatenation of records (a recording file's bytes); throws at the first bad one. */
export function* iterRecords(buf, opts = {}) {
  const u8 = asBytes(buf);
  let off = 0;
  while (off < u8.length) {
    const { record, consumed } = parseRecord(u8.subarray(off), opts);
    yield record;
    off += consumed;
  }
}

/** Canvas sizes of a header: {msb: {width, height}, lsb: {width, height}}. */
export function canvasSizes(h) {
  return {
    msb: { width: h.views * h.tile_width, height: 3 * h.tile_height },
    lsb: { width: h.views * h.tile_width, height: 5 * h.tile_height },
  };
}
