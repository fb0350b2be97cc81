// The clicks (the demo's footfalls) in the sound a WebRTC audio track plays (web/app/audio.js
// attachTrack, docs/AUDIO.md "WebRTC viewers"): an AudioWorklet beside the track's source
// node, so that each onset is known to the sample on the context's clock (currentFrame),
// the same clock the records path schedules on. Posts {frame, level} per onset: the first
// sample above `level` after `quietS` seconds below it (audio.js ONSET_LEVEL / ONSET_QUIET_S).

class ClickFinder extends AudioWorkletProcessor {
  constructor(options) {
    super();
    const o = (options && options.processorOptions) || {};
    this.level = o.level ?? 0.25;
    this.quiet = Math.round((o.quietS ?? 0.2) * sampleRate);
    this.lastLoud = -Infinity;
  }

  process(inputs) {
    const x = inputs[0] && inputs[0][0];
    if (x) {
      for (let i = 0; i < x.length; i++) {
        const a = Math.abs(x[i]);
        if (a > this.level) {
          const f = currentFrame + i;
          if (f - this.lastLoud >= this.quiet) this.port.postMessage({ frame: f, level: a });
          this.lastLoud = f;
        }
      }
    }
    return true;
  }
}

registerProcessor("tele360-click-finder", ClickFinder);
