// Decoder facade: records in, complete frames out, in a worker where possible.
//
//   const dec = createDecoder({onMessage, useWorker = true});
//   dec.push(arrayBuffer)    // one record as received (the buffer is transferred to the worker)
//   dec.gap(reason)          // a transport gap: wait for the next keyframe
//   dec.close()
//
// onMessage receives the messages listed in core.js ("header", "probe", "planes",
// "decoded", "gap", "fallback", "record-error"). With useWorker false (URL ?worker=0) the
// same core runs on the main thread; if the worker cannot be started, it falls back to that.

import { StreamDecoderCore } from "./core.js";

export function createDecoder({ onMessage, useWorker = true, options = {} } = {}) {
  if (useWorker && typeof Worker !== "undefined") {
    try {
      return new WorkerDecoder(onMessage, options);
    } catch (e) {
      console.warn("tele360: decoder worker unavailable, decoding on the main thread:", e);
    }
  }
  return new InlineDecoder(onMessage, options);
}

class WorkerDecoder {
  constructor(onMessage, options) {
    this.where = "worker";
    this.worker = new Worker(new URL("./decoder_worker.js", import.meta.url), { type: "module" });
    this.worker.onmessage = (ev) => onMessage(ev.data);
    this.worker.onerror = (ev) => {
      ev.preventDefault && ev.preventDefault();
      onMessage({ type: "fallback", reason: "decoder-failed", detail: `decoder worker failed to run: ${ev.message || "script error"}` });
    };
    this.worker.postMessage({ type: "init", options });
  }

  push(data) {
    const buf = data instanceof ArrayBuffer ? data : data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
    this.worker.postMessage({ type: "record", data: buf }, [buf]);
  }

  gap(reason) {
    this.worker.postMessage({ type: "gap", reason });
  }

  close() {
    this.worker.postMessage({ type: "close" });
    this.worker.terminate();
  }
}

class InlineDecoder {
  constructor(onMessage, options) {
    this.where = "main thread";
    // Deliver asynchronously, like the worker does, so callers see the same ordering.
    this.core = new StreamDecoderCore((msg) => queueMicrotask(() => onMessage(msg)), options);
  }

  push(data) {
    this.core.push(data);
  }

  gap(reason) {
    this.core.gap(reason);
  }

  close() {
    this.core.close();
  }
}
