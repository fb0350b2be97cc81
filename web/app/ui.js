// The viewer's DOM: canvas, status line, frame counter, message overlay, notices and the
// 'save snapshot' button. Every element has a stable id (tests and people rely on them):
//
//   #tele360               root (the page's container; created when missing)
//   #tele360-canvas        the WebGPU canvas
//   #tele360-hud           the overlay strip holding the next four
//   #tele360-status        status line: connection, transport, mode, codec, stream size
//   #tele360-frame         frame counter: "frame <index> · shown <n>" (data-frame-index, data-frames-shown)
//   #tele360-mode          decode mode badge: "WebCodecs" | "server-decoded" (data-mode)
//   #tele360-snapshot      button: save a PNG of the current view (capture())
//   #tele360-message       blocking message box (hidden when empty); data-kind is one of
//                          webgpu-missing, stream-missing, server-gone, failed, error
//     #tele360-message-title, #tele360-message-text
//   #tele360-notices       non-blocking notices (e.g. codec-missing -> server-decoded);
//                          each notice is a <div class="tele360-notice" data-kind=...>
//
// Text only goes in through textContent (never innerHTML): stream names and server
// reasons cannot inject markup.

function el(tag, attrs = {}, parent = null) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "text") e.textContent = v;
    else if (k === "class") e.className = v;
    else e.setAttribute(k, v);
  }
  if (parent) parent.appendChild(e);
  return e;
}

export class ViewerUI {
  constructor(root) {
    if (!root) {
      root = document.getElementById("tele360") || el("div", { id: "tele360" }, document.body);
    }
    this.root = root;
    root.classList.add("tele360-root");
    this.canvas = document.getElementById("tele360-canvas") || el("canvas", { id: "tele360-canvas", "aria-label": "Tele360 live view" }, root);
    this.hud = el("div", { id: "tele360-hud", class: "tele360-hud" }, root);
    this.status = el("span", { id: "tele360-status", class: "tele360-status", role: "status", text: "starting…" }, this.hud);
    this.frame = el("span", { id: "tele360-frame", class: "tele360-frame", text: "frame – · shown 0" }, this.hud);
    this.mode = el("span", { id: "tele360-mode", class: "tele360-mode", text: "" }, this.hud);
    this.snapshot = el("button", { id: "tele360-snapshot", class: "tele360-snapshot", type: "button", title: "Save a PNG of the current view", text: "Save snapshot" }, this.hud);
    this.snapshot.disabled = true;
    this.message = el("div", { id: "tele360-message", class: "tele360-message", role: "alert", hidden: "" }, root);
    this.messageTitle = el("h2", { id: "tele360-message-title" }, this.message);
    this.messageText = el("p", { id: "tele360-message-text" }, this.message);
    this.notices = el("div", { id: "tele360-notices", class: "tele360-notices", "aria-live": "polite" }, root);
    // the template's "not live (yet)" paragraph is replaced by our own messages
    const old = document.getElementById("tele360-notice");
    if (old) old.remove();
  }

  setStatus(text) {
    if (this.status.textContent !== text) this.status.textContent = text;
  }

  setFrame(index, shown) {
    const t = `frame ${index < 0 ? "–" : index} · shown ${shown}`;
    if (this.frame.textContent !== t) this.frame.textContent = t;
    this.frame.dataset.frameIndex = String(index);
    this.frame.dataset.framesShown = String(shown);
  }

  setMode(mode, detail = "") {
    this.mode.dataset.mode = mode || "";
    this.mode.textContent = mode === "server-decoded" ? "server-decoded" : mode === "webcodecs" ? "WebCodecs" : "";
    this.mode.title = detail;
  }

  /** Show the blocking message (kind, title, text) or hide it (kind null). */
  showMessage(kind, title = "", text = "") {
    if (!kind) {
      this.message.hidden = true;
      this.message.dataset.kind = "";
      this.messageTitle.textContent = "";
      this.messageText.textContent = "";
      return;
    }
    this.message.hidden = false;
    this.message.dataset.kind = kind;
    this.messageTitle.textContent = title;
    this.messageText.textContent = text;
  }

  get messageKind() {
    return this.message.hidden ? null : this.message.dataset.kind || null;
  }

  /** Add or replace the notice of a kind (non-blocking). */
  notice(kind, text) {
    let n = this.notices.querySelector(`[data-kind="${kind}"]`);
    if (!text) {
      if (n) n.remove();
      return;
    }
    if (!n) {
      n = el("div", { class: "tele360-notice", "data-kind": kind }, this.notices);
      const close = el("button", { type: "button", class: "tele360-notice-close", title: "Dismiss", "aria-label": "Dismiss", text: "×" }, n);
      close.addEventListener("click", () => n.remove());
      el("span", { class: "tele360-notice-text" }, n);
    }
    n.querySelector(".tele360-notice-text").textContent = text;
    n.classList.remove("tele360-notice-old");
    clearTimeout(n._fade);
    n._fade = setTimeout(() => n.classList.add("tele360-notice-old"), 15000); // stays, but quieter
  }
}

/** Trigger a download of a data URL as `filename`. */
export function downloadDataUrl(url, filename) {
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.appendChild(a);
  a.click();
  a.remove();
}
