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
//   #tele360-toolbar       controls (docs/BROWSER.md), each a <button> (aria-pressed for toggles):
//     #tele360-views         one button per stream view, data-view=I (label I+1; keys 1..9)
//     #tele360-reset, #tele360-autoorbit, #tele360-stereo, #tele360-info-toggle,
//     #tele360-copy-link, #tele360-settings-toggle, #tele360-fullscreen
//     #tele360-streams       <select> of the server's streams (hidden with fewer than two)
//   #tele360-settings      quality and stereo settings (hidden until toggled):
//     #tele360-scale (range), #tele360-scale-auto (checkbox), #tele360-dpr (select),
//     #tele360-baseline (range), #tele360-stereo-mode (select: parallel | cross)
//   #tele360-info          the overlay of numbers ('i'); one <dd data-field=NAME> per field
//   #tele360-playback      recording playback bar (hidden for live streams):
//     #tele360-play (data-state playing|paused|ended), #tele360-step, #tele360-seek (range of
//     frame indices), #tele360-playback-label ("frame K / LAST")
//   #tele360-link          read-only text field with the shareable link (after 'copy link')
//
// Text only goes in through textContent (never innerHTML): stream names and server
// reasons cannot inject markup.

export function el(tag, attrs = {}, parent = null) {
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
    this.canvas = root.querySelector("#tele360-canvas") || el("canvas", { id: "tele360-canvas", "aria-label": "Tele360 live view" }, root);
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
    this.buildControls(root);
  }

  buildControls(root) {
    const btn = (id, text, title, parent, toggle = false) => {
      const b = el("button", { id, type: "button", class: "tele360-btn", title, "aria-label": title, text }, parent);
      if (toggle) b.setAttribute("aria-pressed", "false");
      return b;
    };
    const tb = (this.toolbar = el("div", { id: "tele360-toolbar", class: "tele360-toolbar", role: "toolbar", "aria-label": "Viewer controls" }, root));
    this.views = el("div", { id: "tele360-views", class: "tele360-views", role: "group", "aria-label": "Input camera views" }, tb);
    this.reset = btn("tele360-reset", "Reset", "Reset the view (R)", tb);
    this.autoOrbit = btn("tele360-autoorbit", "Auto-orbit", "Turn around the performer (O)", tb, true);
    this.stereo = btn("tele360-stereo", "Stereo", "Side-by-side stereo (V)", tb, true);
    this.infoToggle = btn("tele360-info-toggle", "Info", "Show the numbers (I)", tb, true);
    this.copyLink = btn("tele360-copy-link", "Copy link", "Copy a link to this view (L)", tb);
    this.settingsToggle = btn("tele360-settings-toggle", "Quality", "Render quality and stereo settings", tb, true);
    this.fullscreen = btn("tele360-fullscreen", "Full screen", "Full screen (F)", tb);
    this.streams = el("select", { id: "tele360-streams", class: "tele360-streams", title: "Streams on this server", "aria-label": "Stream" }, tb);
    this.streams.hidden = true;

    const st = (this.settings = el("div", { id: "tele360-settings", class: "tele360-panel tele360-settings", role: "group", "aria-label": "Settings" }, root));
    st.hidden = true;
    const row = (label, control) => {
      const r = el("label", { class: "tele360-row" }, st);
      el("span", { class: "tele360-row-label", text: label }, r);
      r.appendChild(control);
      const v = el("span", { class: "tele360-row-value" }, r);
      return v;
    };
    this.scale = el("input", { id: "tele360-scale", type: "range", min: "0.25", max: "1", step: "0.05", value: "1" });
    this.scaleValue = row("Render scale", this.scale);
    this.scaleAuto = el("input", { id: "tele360-scale-auto", type: "checkbox" });
    this.scaleAutoValue = row("Auto scale", this.scaleAuto);
    this.dpr = el("select", { id: "tele360-dpr" });
    for (const v of ["1", "1.5", "2", "3"]) el("option", { value: v, text: `${v}x` }, this.dpr);
    this.dprValue = row("Pixel ratio cap", this.dpr);
    this.baseline = el("input", { id: "tele360-baseline", type: "range", min: "0", max: "0.3", step: "0.005", value: "0.064" });
    this.baselineValue = row("Stereo baseline", this.baseline);
    this.stereoMode = el("select", { id: "tele360-stereo-mode" });
    el("option", { value: "parallel", text: "parallel (left eye left)" }, this.stereoMode);
    el("option", { value: "cross", text: "cross-eyed (left eye right)" }, this.stereoMode);
    row("Stereo layout", this.stereoMode);

    this.info = el("div", { id: "tele360-info", class: "tele360-panel tele360-info", "aria-live": "off" }, root);
    this.info.hidden = true;
    this.infoList = el("dl", { class: "tele360-info-list" }, this.info);
    this.infoFields = new Map();

    // the playback bar and the status line stack at the bottom (whatever their heights)
    this.bottom = el("div", { id: "tele360-bottom", class: "tele360-bottom" }, root);
    const pb = (this.playback = el("div", { id: "tele360-playback", class: "tele360-playback", role: "group", "aria-label": "Playback" }, this.bottom));
    this.bottom.appendChild(this.hud);
    pb.hidden = true;
    this.play = btn("tele360-play", "Pause", "Play / pause the recording (Space)", pb);
    this.step = btn("tele360-step", "Step", "Next frame (.)", pb);
    this.seek = el("input", { id: "tele360-seek", type: "range", min: "0", max: "0", step: "1", value: "0", "aria-label": "Seek to frame" }, pb);
    this.playbackLabel = el("span", { id: "tele360-playback-label", class: "tele360-playback-label", text: "frame –" }, pb);
    this.link = el("input", { id: "tele360-link", class: "tele360-link", type: "text", readonly: "", "aria-label": "Link to this view" }, root);
    this.link.hidden = true;
  }

  setPressed(button, on) {
    button.setAttribute("aria-pressed", on ? "true" : "false");
  }

  /** One button per stream view (data-view=I). onPick(I). */
  setViews(n, onPick) {
    if (this.views.childElementCount === n) return;
    this.views.textContent = "";
    for (let i = 0; i < n; i++) {
      const b = el("button", { type: "button", class: "tele360-btn tele360-view", "data-view": String(i), text: String(i + 1),
        title: `Input camera view:${i}${i < 9 ? ` (key ${i + 1})` : ""}`, "aria-label": `Input camera ${i + 1}` }, this.views);
      b.addEventListener("click", () => onPick(i));
    }
  }

  markView(index) {
    for (const b of this.views.children) b.setAttribute("aria-current", String(Number(b.dataset.view) === index));
  }

  /** The overlay: [[field, label, text]...] in order. */
  setInfo(rows) {
    for (const [field, label, text] of rows) {
      let dd = this.infoFields.get(field);
      if (!dd) {
        el("dt", { text: label }, this.infoList);
        dd = el("dd", { "data-field": field }, this.infoList);
        this.infoFields.set(field, dd);
      }
      if (dd.textContent !== text) dd.textContent = text;
    }
  }

  setStreams(list, current, onPick) {
    const ids = list.map((s) => s.id);
    const key = JSON.stringify(ids);
    this.streams.hidden = ids.length < 2;
    if (this.streams.dataset.key !== key) {
      this.streams.dataset.key = key;
      this.streams.textContent = "";
      if (!ids.includes(current)) ids.unshift(current);
      for (const s of ids) {
        const info = list.find((x) => x.id === s);
        const label = info && info.state && info.state !== "live" && info.state !== "ready" ? `${s} (${info.state})` : s;
        el("option", { value: s, text: label }, this.streams);
      }
      this.streams.onchange = () => onPick(this.streams.value);
    }
    this.streams.value = current;
  }

  setPlayback(st, shownIndex, dragging) {
    this.playback.hidden = !st;
    if (!st) return;
    this.play.dataset.state = st.state;
    this.play.textContent = st.state === "playing" ? "Pause" : "Play";
    this.setPressed(this.play, st.state === "playing");
    this.seek.min = String(st.first_frame ?? 0);
    this.seek.max = String(st.last_frame ?? 0);
    const idx = shownIndex >= 0 ? shownIndex : st.frame_index;
    if (!dragging && idx !== null && idx !== undefined) this.seek.value = String(idx);
    const label = `frame ${idx ?? "–"} / ${st.last_frame ?? "?"}${st.state === "playing" ? "" : ` (${st.state})`}`;
    if (this.playbackLabel.textContent !== label) this.playbackLabel.textContent = label;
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
