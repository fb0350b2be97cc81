// <tele360-player>: the viewer as an element to embed in any page (docs/PUBLISH.md
// "Embedding"), from this one ES module, no build step:
//
//   <script type="module" src="https://HOST/player/web/player.js"></script>
//   <tele360-player src="https://HOST/take1/manifest.json" autoplay loop controls
//                   camera="orbit:30,10" background="#202020" poster="poster.png"></tele360-player>
//
// Attributes (read when the element is connected; change src to load another recording):
//   src          a published recording's manifest.json (tele360 publish), relative to the page
//   autoplay     play at once (else the first frame is shown, paused)
//   loop         start again after the last frame
//   controls     the toolbar, playback bar and HUD (without: the picture only)
//   camera       the start camera: view:I | orbit:AZ,EL[,DIST[,FOVY]] | camera JSON
//   background   #rrggbb or r,g,b
//   rate         playback rate (1 = the recording's fps)
//   poster       an image shown until the first frame is drawn
//   page         the element is the page's own viewer (the server's /view/ID page,
//                server/templates/viewer.html): its settings are the page's (the template's
//                config, data-stream, the URL's parameters: web/app/config.js readConfig), it
//                keeps the URL in step with the camera and takes keys from the whole window,
//                as a page that is nothing but the viewer should; src and the attributes above
//                but controls are not read
//
// By default the element fills its container (web/style.css, at zero specificity: any rule of
// the page wins). Several players on one page share one GPU device (web/gpu/device.js sharedDevice). Each
// sizes to its container (the canvas follows the element's box: ResizeObserver), pauses while
// it is off screen (IntersectionObserver) and plays on when it is back, and takes keys only
// while it has the focus. `.state` is the same object as a viewer page's
// window.tele360.state; `.capture(opts)` the same capture; `.api` the whole window.tele360 API
// (web/app/api.js). A page whose window.tele360 is unset gets the first player's API there.

import { ViewerApp } from "./app/app.js";
import { pageApi } from "./app/api.js";
import { readConfig } from "./app/config.js";
import { errText } from "./app/messages.js";
import { ViewerUI } from "./app/ui.js";

const STYLE = new URL("./style.css", import.meta.url).toString();

function loadStyle() {
  if (document.querySelector("link[data-tele360-style]")) return;
  const link = document.createElement("link");
  link.rel = "stylesheet";
  link.href = STYLE;
  link.dataset.tele360Style = "";
  document.head.appendChild(link);
}

export class Tele360Player extends HTMLElement {
  static get observedAttributes() { return ["src"]; }

  constructor() {
    super();
    this.app = null;
    this.api = null;
    this.pausedOffscreen = false;
  }

  get state() { return this.app ? this.app.state : null; }
  capture(opts) { return this.app ? this.app.capture(opts) : Promise.reject(new Error("the player has not started")); }
  playback(action, value) { return this.app.playbackAction(action, value); }

  connectedCallback() {
    if (!this.app && (this.getAttribute("src") || this.hasAttribute("page"))) this.open();
  }

  disconnectedCallback() {
    this.teardown();
  }

  attributeChangedCallback(name, old, value) {
    if (name === "src" && old !== null && old !== value && this.isConnected) {
      this.teardown();
      this.open();
    }
  }

  /** The element's settings as a viewer config (web/app/config.js readConfig). */
  config() {
    if (this.hasAttribute("page")) return readConfig();
    const has = (a) => this.hasAttribute(a);
    const src = new URL(this.getAttribute("src"), document.baseURI).href;
    return readConfig({
      manifest: src, stream: src, autoplay: has("autoplay"), loop: has("loop"),
      camera: this.getAttribute("camera") || null,
      background: this.getAttribute("background") || undefined,
      rate: this.getAttribute("rate"),
    });
  }

  open() {
    loadStyle();
    const root = document.createElement("div");
    root.className = "tele360-embedded";
    if (!this.hasAttribute("controls")) root.classList.add("tele360-no-controls");
    this.replaceChildren(root);
    const poster = this.getAttribute("poster");
    if (poster) {
      const img = document.createElement("img");
      img.className = "tele360-poster";
      img.alt = "";
      img.src = new URL(poster, document.baseURI).href;
      root.appendChild(img);
    }
    const ui = new ViewerUI(root);
    const app = new ViewerApp(this.config(), ui);
    this.app = app;
    this.api = pageApi(app);
    if (!window.tele360 || window.tele360 instanceof Element) window.tele360 = this.api;
    app.start().then(() => this.watchVisibility(), (e) => app.fatal("error", "The player failed to start", errText(e)));
    // the poster goes once a frame is on screen
    app.renderLoop.waitForFrame(null, { timeoutMs: 3600_000 }).then(() => root.querySelector(".tele360-poster")?.remove(), () => {});
  }

  /** Off screen: pause (no fetching, decoding or drawing for nobody); back: play on. */
  watchVisibility() {
    if (typeof IntersectionObserver === "undefined") return;
    this.visibility = new IntersectionObserver((entries) => {
      const visible = entries[entries.length - 1].isIntersecting;
      const pb = this.app && this.app.playback;
      const st = this.app && this.app.state.playback;
      if (!pb || !st) return;
      if (!visible && st.state === "playing") {
        this.pausedOffscreen = true;
        pb.pause();
      } else if (visible && this.pausedOffscreen) {
        this.pausedOffscreen = false;
        pb.play();
      }
      this.app.state.offscreen = !visible;
    });
    this.visibility.observe(this);
  }

  teardown() {
    if (this.visibility) this.visibility.disconnect();
    this.visibility = null;
    if (this.app) this.app.close();
    if (window.tele360 === this.api) window.tele360 = undefined;
    this.app = null;
    this.api = null;
  }
}

if (!customElements.get("tele360-player")) customElements.define("tele360-player", Tele360Player);
