// Decoder worker: parses records and runs the WebCodecs decoders (or inflates
// server-decoded records) off the main thread. A module worker around StreamDecoderCore.
//
// Main -> worker: {type: "record", data: ArrayBuffer} (transferred), {type: "gap", reason},
//                 {type: "close"}
// Worker -> main: the messages of StreamDecoderCore (see core.js), plane buffers transferred.

import { StreamDecoderCore } from "./core.js";

let core = null;

function emit(msg, transfer) {
  self.postMessage(msg, transfer || []);
}

self.onmessage = (ev) => {
  const m = ev.data;
  if (m.type === "init") {
    if (core) core.close();
    core = new StreamDecoderCore(emit, m.options || {});
    emit({ type: "ready", webcodecs: typeof VideoDecoder !== "undefined" });
    return;
  }
  if (!core) return;
  if (m.type === "record") core.push(m.data);
  else if (m.type === "gap") core.gap(m.reason || "transport gap");
  else if (m.type === "stats") emit({ type: "stats", stats: { ...core.stats } });
  else if (m.type === "close") {
    core.close();
    core = null;
  }
};

self.onerror = (e) => {
  emit({ type: "fallback", reason: "decoder-failed", detail: `decoder worker error: ${e.message || e}` });
};
