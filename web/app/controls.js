// The toolbar, settings panel, playback bar and keys (docs/BROWSER.md "Controls"), wired to
// the app's actions; and the settings panel kept in step with the state.

/** Wire every control of the ui (ui.js) to the app. */
export function setupControls(app) {
  const ui = app.ui;
  const toggleStereo = () => app.setStereo(app.stereo.mode ? null : ui.stereoMode.value || "parallel");
  ui.snapshot.addEventListener("click", () => app.saveSnapshot());
  ui.reset.addEventListener("click", () => app.resetView());
  ui.autoOrbit.addEventListener("click", () => app.setAutoOrbit(!app.autoOrbit.on));
  ui.stereo.addEventListener("click", toggleStereo);
  ui.infoToggle.addEventListener("click", () => app.setInfo(!app.state.info));
  ui.copyLink.addEventListener("click", () => { app.copyLink(); });
  ui.settingsToggle.addEventListener("click", () => {
    ui.settings.hidden = !ui.settings.hidden;
    ui.setPressed(ui.settingsToggle, !ui.settings.hidden);
  });
  ui.fullscreen.addEventListener("click", () => toggleFullscreen(ui.root));
  ui.scale.addEventListener("input", () => app.setQuality({ scale: Number(ui.scale.value), auto: false }));
  ui.scaleAuto.addEventListener("change", () => app.setQuality({ auto: ui.scaleAuto.checked }));
  ui.dpr.addEventListener("change", () => app.setQuality({ dprCap: Number(ui.dpr.value) }));
  ui.baseline.addEventListener("input", () => app.setStereo(app.stereo.mode || ui.stereoMode.value, Number(ui.baseline.value)));
  ui.stereoMode.addEventListener("change", () => { if (app.stereo.mode) app.setStereo(ui.stereoMode.value); });
  ui.play.addEventListener("click", () => app.playbackAction("toggle"));
  ui.step.addEventListener("click", () => app.playbackAction("step"));
  ui.seek.addEventListener("input", () => { app.seekDragging = true; ui.playbackLabel.textContent = `seek to ${ui.seek.value}`; });
  ui.seek.addEventListener("change", () => {
    app.seekDragging = false;
    app.playbackAction("seek", Number(ui.seek.value));
  });
  // an embedded player (<tele360-player>, several on a page) takes keys only while it has the focus
  const keys = app.config.embedded ? ui.root : window;
  if (app.config.embedded && !ui.root.hasAttribute("tabindex")) ui.root.tabIndex = 0;
  keys.addEventListener("keydown", (e) => onKey(app, e, toggleStereo));
}

export function toggleFullscreen(root) {
  try {
    if (document.fullscreenElement) document.exitFullscreen();
    else if (root.requestFullscreen) root.requestFullscreen();
    else if (root.webkitRequestFullscreen) root.webkitRequestFullscreen();
  } catch (_) { /* refused */ }
}

/** Keys: 1..9 views, 0 / r reset, o auto-orbit, i overlay, v stereo, l link, f fullscreen,
 * space / . / , playback, arrows orbit (shift: faster), + / - zoom. */
function onKey(app, e, toggleStereo) {
  if (e.defaultPrevented || e.ctrlKey || e.metaKey || e.altKey) return;
  const t = e.target;
  if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA" || t.isContentEditable)) return;
  const k = e.key;
  const playback = !!app.playback;
  let handled = true;
  if (/^[1-9]$/.test(k)) handled = app.snapView(Number(k) - 1);
  else if (k === "0" || k === "r" || k === "R") app.resetView();
  else if (k === "o" || k === "O") app.setAutoOrbit(!app.autoOrbit.on);
  else if (k === "i" || k === "I") app.setInfo(!app.state.info);
  else if (k === "v" || k === "V") toggleStereo();
  else if (k === "l" || k === "L") app.copyLink();
  else if (k === "f" || k === "F") toggleFullscreen(app.ui.root);
  else if (k === " " && playback) app.playbackAction("toggle");
  else if (k === "." && playback) app.playbackAction("step");
  else if (k === "," && playback && app.state.frameIndex > 0) app.playbackAction("seek", app.state.frameIndex - 1);
  else if (k.startsWith("Arrow") || k === "+" || k === "=" || k === "-" || k === "_") {
    const step = e.shiftKey ? 20 : 5;
    app.moveCamera((cam) => {
      if (k === "ArrowLeft") cam.orbitBy(step, 0);
      else if (k === "ArrowRight") cam.orbitBy(-step, 0);
      else if (k === "ArrowUp") cam.orbitBy(0, step);
      else if (k === "ArrowDown") cam.orbitBy(0, -step);
      else if (k === "+" || k === "=") cam.zoomBy(0.9);
      else cam.zoomBy(1 / 0.9);
    });
  } else handled = false;
  if (handled) e.preventDefault();
}

/** The settings panel's quality controls from the Quality state. */
export function syncQualityUI(ui, q) {
  ui.scale.value = String(q.scale);
  ui.scaleValue.textContent = `${Math.round(q.scale * 100)}%`;
  ui.scaleAuto.checked = q.auto;
  ui.scaleAutoValue.textContent = q.auto ? "on" : "off";
  if (![...ui.dpr.options].some((o) => o.value === String(q.dprCap))) {
    const o = document.createElement("option");
    o.value = String(q.dprCap);
    o.textContent = `${q.dprCap}x`;
    ui.dpr.appendChild(o);
  }
  ui.dpr.value = String(q.dprCap);
  ui.dprValue.textContent = `device ${window.devicePixelRatio || 1}`;
}

/** The Stereo button and the settings panel's stereo controls. */
export function syncStereoUI(ui, stereo) {
  ui.setPressed(ui.stereo, !!stereo.mode);
  ui.baseline.value = String(stereo.baseline);
  ui.baselineValue.textContent = `${stereo.baseline.toFixed(3)}`;
  if (stereo.mode) ui.stereoMode.value = stereo.mode;
}
