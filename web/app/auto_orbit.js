// Auto-orbit ('o', ?autoorbit=1): the camera turns around the performer at `speed` degrees
// per second. One chain of ticks, each scheduling the next with nextFrame (an animation
// frame, or a timer where the page gets none: a hidden or throttled tab); scheduling always
// cancels the pending tick first, so however often the timer path runs while the tab is
// hidden, one chain runs after it is shown again (tests/test_browser_ux.py).

import { nextFrame } from "./render_loop.js";

export class AutoOrbit {
  /** turn(degrees): turn the camera (called once per tick). */
  constructor({ speed = 20, turn }) {
    this.speed = speed;
    this.turn = turn;
    this.on = false;
    this.last = 0;
    this.cancel = null; // the pending tick's nextFrame cancel
    this.chains = 0; // pending ticks (0 or 1: window.tele360.debug.orbitChains)
    this.ticks = 0; // ticks run (window.tele360.debug.orbitTicks)
  }

  set(on) {
    this.on = !!on;
    this.unschedule();
    if (this.on) {
      this.last = performance.now();
      this.schedule();
    }
    return this.on;
  }

  schedule() {
    this.unschedule();
    this.chains++;
    this.cancel = nextFrame(() => {
      this.cancel = null;
      this.chains--;
      this.tick();
    });
  }

  unschedule() {
    if (!this.cancel) return;
    this.cancel();
    this.cancel = null;
    this.chains--;
  }

  tick() {
    if (!this.on) return;
    this.ticks++;
    const now = performance.now();
    const dt = Math.min(0.25, (now - this.last) / 1000);
    this.last = now;
    this.turn(this.speed * dt);
    this.schedule();
  }
}
