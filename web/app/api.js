// window.tele360: the page's API for tests, benchmarks and people at the console (listed in
// web/main.js's header and docs/BROWSER.md "window.tele360"). Every name here is relied on
// by tests/test_browser_*.py or benchmarks/bench_browser*.py: add, do not rename.

export function pageApi(app) {
  const loop = app.renderLoop;
  return {
    version: 1,
    get state() { return app.state; },
    get config() { return app.config; },
    capture: (opts) => app.capture(opts),
    get stats() { return app.stats(); },
    setCamera: (spec) => app.setCamera(spec),
    getCamera: () => app.cameraJson(),
    cameraInfo: () => app.cam.info(),
    snapView: (i) => app.snapView(i),
    resetView: () => app.resetView(),
    setAutoOrbit: (on) => app.setAutoOrbit(on),
    setStereo: (mode, baseline) => app.setStereo(mode, baseline),
    enterXR: (mode) => app.xr.enter(mode),
    eyeViews: (camera) => app.eyeViews(camera || app.cameraJson()),
    setQuality: (q) => app.setQuality(q),
    setInfo: (on) => app.setInfo(on),
    link: () => app.link(),
    copyLink: () => app.copyLink(),
    recentreAt: (x, y) => app.recentreAt(x, y),
    playback: (action, frame) => app.playbackAction(action, frame),
    refreshStreams: () => app.refreshStreams(),
    readbackCodes: () => app.readbackCodes(),
    waitForFrame: (index, opts) => loop.waitForFrame(index, opts),
    hold: () => loop.hold(),
    release: () => loop.release(),
    saveSnapshot: () => app.saveSnapshot(),
    timeStages: (n) => app.gpu.enqueue(() => app.gpu.pipeline.timeStages(n)),
    transportStats: () => (app.session.transport ? { ...app.session.transport.stats } : null),
    // the sound (web/app/audio.js) and A/V sync: clicks heard {captureTs, outAt}, frames
    // presented {frameIndex, captureTs, presentedAt, heardAt} (performance.now() times)
    audio: {
      stats: () => app.audio.stats(),
      events: () => app.audio.events.slice(),
      presented: () => app.renderLoop.presented.slice(),
      setMuted: (m) => app.audio.setMuted(m),
      setVolume: (v) => app.audio.setVolume(v),
    },
    // internals tests look at: orbitChains, the auto-orbit ticks pending (0 or 1), orbitTicks, those run
    debug: {
      get orbitChains() { return app.autoOrbit.chains; },
      get orbitTicks() { return app.autoOrbit.ticks; },
    },
    get pipeline() { return app.gpu.pipeline; },
    get app() { return app; },
  };
}
