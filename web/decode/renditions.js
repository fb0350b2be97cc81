// Picking a rendition before connecting (docs/SERVER.md "Renditions", docs/FORMAT.md 6.1).
//
// A stream may carry the same frames in several codecs (e.g. HEVC and VP9). The server lists
// them, primary first, in GET /api/streams ("renditions": codec, codec_strings, views, tile
// size, ws_url). The viewer takes the first one this browser's WebCodecs can decode
// (VideoDecoder.isConfigSupported for both streams) and connects to its ws_url
// (/ws/NAME?codec=CODEC); only when it can decode none does it ask for server-side decoding.
// A stream with one rendition is left to the decoder core's own probe and fallback.
// ?codec=CODEC in the page URL forces a rendition (no probe). A published recording
// (web/transport/static_recording.js) is chosen among by the same rule (firstDecodable).

import { configSupported } from "./core.js";
import { withQueryParam } from "../transport/ws.js";

const PREPARING_POLL_MS = 500; // a demo whose encode has not started yet lists no renditions
const PREPARING_TRIES = 10;

async function streamEntry(url, id, fetchFn) {
  for (let i = 0; i < PREPARING_TRIES; i++) {
    let list = null;
    try {
      const r = await fetchFn(url, { cache: "no-store" });
      list = r.ok ? await r.json() : null;
    } catch (_) {
      return null;
    }
    const entry = Array.isArray(list) ? list.find((s) => s && s.id === id) : null;
    if (!entry || (entry.renditions && entry.renditions.length) || !["starting", "preparing"].includes(entry.state)) {
      return entry;
    }
    await new Promise((res) => setTimeout(res, PREPARING_POLL_MS));
  }
  return null;
}

/** ``ws`` (a path with or without a query) asking for rendition ``codec``: the other
 * parameters (e.g. the page's ?session=ID playback cursor) are kept. */
export function withCodec(ws, codec) {
  return withQueryParam(ws, "codec", codec);
}

/** The first of `renditions` (primary first: codec, codec_strings, views, tile_width,
 * tile_height) this browser's WebCodecs decodes: {rendition (null: none), refused: ["CODEC:
 * why", ...]}. The live page's choice and a published recording's (web/app/session.js). */
export async function firstDecodable(renditions) {
  const refused = [];
  for (const r of renditions) {
    const res = await configSupported(r);
    if (res.ok) return { rendition: r, refused };
    refused.push(`${r.codec.toUpperCase()}: ${res.detail}`);
  }
  return { rendition: null, refused };
}

/** Choose the stream's rendition for this browser; updates ``config.ws`` (and, when no
 * rendition decodes here, ``state.mode``/``state.modeReason`` to server-decoded). Returns
 * {codec, how} or null when there was nothing to choose. Never throws. */
export async function chooseRendition(config, state, { fetchFn = fetch, search = location.search } = {}) {
  if (config.decoded) return null; // ?decoded=1 asked for server decoding
  const forced = new URLSearchParams(search).get("codec");
  if (forced) {
    config.ws = withCodec(config.ws, forced);
    state.rendition = forced;
    return { codec: forced, how: "?codec= in the page URL" };
  }
  const entry = await streamEntry(config.streams || "/api/streams", config.stream, fetchFn);
  const renditions = (entry && entry.renditions) || [];
  if (renditions.length < 2) return null;
  const { rendition: r, refused } = await firstDecodable(renditions);
  if (r) {
    config.ws = withCodec(config.ws, r.codec);
    state.rendition = r.codec;
    return { codec: r.codec, how: "the first rendition WebCodecs decodes", refused };
  }
  state.mode = "server-decoded";
  state.modeReason = `this browser decodes none of the stream's renditions (${refused.join("; ")})`;
  state.rendition = null;
  return { codec: null, how: "server-decoded", refused };
}
