"""Per-viewer rung selection: which rung of a stream's bitrate ladder each viewer gets
(docs/NETWORK.md "The policy").

The server decides, as an SFU picks simulcast layers, because it sees what the viewer cannot:
how fast its socket drains. Each viewer's :class:`RungController` is fed

- **link samples** after every send (:meth:`RungController.on_sample`): the delivery rate
  and whether it was app-limited (TCP_INFO on WebSocket viewers; bytes drained from the data
  channel on WebRTC viewers), the round-trip time, and the queue delay (how long the oldest
  record still waiting for this viewer has waited, server queue plus what the kernel holds,
  plus the round trip above the lowest seen: the queue standing in the network);
- **overflows** (:meth:`RungController.on_overflow`): the queue delay passed the latency
  budget, the hub skipped the viewer to the next keyframe;
- **the viewer's own reports** (:meth:`RungController.on_report`): its glass-to-glass
  latency and decode rate (a tablet that cannot decode the top rung in real time gets a
  lower one, whatever its link).

What was taken from where:

- the **bottleneck estimate** from delivery-rate samples that were not app-limited (BBR's
  delivery-rate sampling, as TCP_INFO reports it); app-limited samples only raise it, as a
  lower bound (a link faster than the stream never shows its capacity). Two of them:
  ``capacity_bps``, the best sample of the last ``CAPACITY_WINDOW_S`` (BBR's own max filter:
  a delivery-rate sample can read low for many reasons -- a burst shorter than the pipe, a
  loss being repaired -- but hardly ever high), which the steps up and the down on a low
  estimate use; and ``estimate_bps``, an EWMA that follows a drop within a few samples, which
  picks the rung to step down to once the queue says the link is overused;
- **down at once, up slowly** with a safety factor, as dash.js's throughput rule (0.9) and
  LiveKit's layer selection do: down to the best rung under ``SAFETY`` x estimate as soon as
  the estimate or the delay says so; up, only with the delay low and after ``UP_HOLD_S``,
  to the best rung ``capacity_bps`` carries with ``UP_MARGIN`` to spare (LiveKit's highest
  layer under the estimate; several rungs at once where the link carries them), or, with no
  bottleneck seen for ``PROBE_STALE_S`` (the link is faster than anything sent), a probe of
  the next rung;
- **down to what the socket drains**: once the link is overused (the delay, or an overflow)
  the rung to step down to is sized by the lowest of the two estimates and ``drain_bps``,
  the bytes the viewer's socket passed on over the last ``DRAIN_WINDOW_S`` (with a standing
  queue that is the link's rate): after a sudden drop the EWMA still reads the old rate
  (a stalled sender feeds it few samples) and stepped down one rung per keyframe; the drain
  rate goes to the rung that fits in one step;
- **delay-based overuse** as WebRTC's GCC: a queue delay above half the budget is overuse,
  whatever the estimate says. The delay is the lowest of the last ``DELAY_WINDOW_S`` (CoDel's
  standing queue): a keyframe's burst or a moment the server was busy passes, a queue that
  stays is overuse;
- a viewer's first step up waits ``UP_HOLD_S`` after its first sample (the joiner's replayed
  GOP is still draining then: its first keyframe is no evidence of a fast link);
- **a probe fails on a standing queue**: within ``FAILED_PROBE_S`` of a step up, a standing
  queue delay above ``DELAY_LOW`` x the budget (the mark that already forbids a step up)
  steps back down at once. A rung a few per cent over the link builds its queue slowly, and
  its delivery-rate samples straddle the rung's rate (a token bucket lets bursts through
  above the rate), so neither the overuse mark nor the capacity filter said so for seconds;
  GCC likewise reads overuse from the delay's trend, not only its size;
- **hysteresis**: a probe that fails (down again within ``FAILED_PROBE_S``) doubles the
  wait before the next probe of that rung (up to ``MAX_PROBE_WAIT_S``), so a steady link
  settles instead of oscillating.

Switches take effect at the next keyframe (server/hub.py): only there does the picture stay
correct. The controller is pure logic (no I/O, the clock is passed in), so tests drive it
with synthetic samples.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

SAFETY = 0.85  # choose a rung whose rate is at most this share of the estimate
UP_MARGIN = 1.15  # go up only when the estimate is this much above the next rung's rate
EWMA = 0.25  # weight of a new bottleneck sample
CAPACITY_WINDOW_S = 2.0  # capacity_bps: the best delivery rate of this long (BBR's max filter)
DELAY_WINDOW_S = 0.2  # the queue delay decided on: the lowest of this long (a standing queue)
DRAIN_WINDOW_S = 0.3  # drain_bps: bytes the socket passed on over this long
DELAY_OVERUSE = 0.5  # queue delay above this share of the budget: step down
DELAY_LOW = 0.2  # ... below this share: a step up may be tried
# time at a rung (and since the last down) before stepping up; under a second so that with
# keyframes a second apart each step up takes one GOP, not two (a 1 s hold missed the next
# keyframe by milliseconds)
UP_HOLD_S = 0.9
PROBE_STALE_S = 2.0  # no bottleneck sample for this long: the link is faster than the stream
FAILED_PROBE_S = 5.0  # a down within this long after an up: that probe failed
MIN_PROBE_WAIT_S = 2.0
MAX_PROBE_WAIT_S = 60.0
REPORT_FPS_LOW = 0.8  # a viewer decoding under this share of the frame rate is overloaded


@dataclass
class Switch:
    t: float
    from_rung: int
    to_rung: int
    why: str


@dataclass
class RungController:
    """The rung decision for one viewer of a ladder of ``n_rungs`` (rung 0 is the best).

    ``rates_bps()`` returns the rungs' current bit rates (measured by the stream);
    ``pinned`` (``?rung=``) fixes the rung; ``budget_s`` is the latency budget."""

    n_rungs: int
    rates_bps: "callable"
    budget_s: float = 0.3
    fps: float = 30.0
    pinned: int | None = None
    start_rung: int | None = None  # None: the lowest (and climb): a first frame at once, everywhere
    rung: int = field(init=False)
    estimate_bps: float | None = field(init=False, default=None)
    estimate_at: float = field(init=False, default=-math.inf)  # last bottleneck sample
    delay_s: float = field(init=False, default=0.0)  # the standing queue delay (lowest of DELAY_WINDOW_S)
    first_at: float | None = field(init=False, default=None)  # the first sample or decision
    rtt_s: float | None = field(init=False, default=None)
    changed_at: float = field(init=False, default=-math.inf)
    down_at: float = field(init=False, default=-math.inf)
    switches: collections.deque = field(init=False, default_factory=lambda: collections.deque(maxlen=50))
    switch_count: int = field(init=False, default=0)
    overflows: int = field(init=False, default=0)
    report: dict | None = field(init=False, default=None)
    _probe_wait: dict = field(init=False, default_factory=dict)  # rung -> seconds to wait before probing it
    _last_up: tuple[float, int] | None = field(init=False, default=None)
    _rates: collections.deque = field(init=False, default_factory=collections.deque)  # (t, bps) for capacity_bps
    _delays: collections.deque = field(init=False, default_factory=collections.deque)  # (t, s) for delay_s
    _drained: collections.deque = field(init=False, default_factory=collections.deque)  # (t, bytes) for drain_bps

    def __post_init__(self):
        if self.pinned is not None:
            self.rung = self.pinned
        elif self.start_rung is not None:
            self.rung = min(max(self.start_rung, 0), self.n_rungs - 1)
        else:
            self.rung = self.n_rungs - 1

    def resize(self, n_rungs: int) -> None:
        """The stream's header changed to a ladder of ``n_rungs``."""
        self.n_rungs = max(1, n_rungs)
        if self.pinned is not None:
            self.pinned = min(self.pinned, self.n_rungs - 1)
        self.rung = min(self.rung, self.n_rungs - 1)

    # ---- inputs -----------------------------------------------------------------------------
    def on_sample(self, now: float, *, delivery_bps: float | None, app_limited: bool, queue_delay_s: float,
                  rtt_s: float | None = None, drained_bytes: int | None = None) -> None:
        """After a send: the link meter's delivery-rate sample (None: no new one since the
        last send), whether it was app-limited, the queue delay, the round trip, and how many
        bytes the viewer's socket has passed on in all (sent less what still waits unsent)."""
        if self.first_at is None:
            self.first_at = now
        if drained_bytes is not None:
            self._drained.append((now, drained_bytes))
            while len(self._drained) > 2 and now - self._drained[1][0] >= DRAIN_WINDOW_S:
                self._drained.popleft()
        self._delays.append((now, queue_delay_s))
        while self._delays and now - self._delays[0][0] > DELAY_WINDOW_S:
            self._delays.popleft()
        self.delay_s = min(min(d for _, d in self._delays), queue_delay_s)
        if rtt_s is not None:
            self.rtt_s = rtt_s
        while self._rates and now - self._rates[0][0] > CAPACITY_WINDOW_S:
            self._rates.popleft()
        if delivery_bps is not None and delivery_bps > 0:
            if not app_limited:
                self.estimate_bps = delivery_bps if self.estimate_bps is None else (
                    (1 - EWMA) * self.estimate_bps + EWMA * delivery_bps)
                self.estimate_at = now
                self._rates.append((now, delivery_bps))
            elif self.estimate_bps is None or delivery_bps > self.estimate_bps:
                self.estimate_bps = delivery_bps  # a lower bound: the link carried at least this
            if app_limited and delivery_bps > (self.capacity_bps or 0.0):
                self._rates.append((now, delivery_bps))  # (a lower bound, as above)

    @property
    def capacity_bps(self) -> float | None:
        """The best delivery rate of the last CAPACITY_WINDOW_S (None: none); what the path
        carries when the sender keeps it busy."""
        return max((b for _, b in self._rates), default=None)

    @property
    def drain_bps(self) -> float | None:
        """What the socket passed on over about the last DRAIN_WINDOW_S up to the last sample
        (None: under half of that measured)."""
        return self.drain_bps_at(None)

    def drain_bps_at(self, now: float | None) -> float | None:
        """As drain_bps, over the DRAIN_WINDOW_S before ``now``: bytes not reported since the
        last sample were not passed on (a send stuck behind a slow link reports nothing, and
        that is what the link carried), so a stall reads as the low rate it is."""
        if len(self._drained) < 2 and now is None:
            return None
        if not self._drained:
            return None
        t1, b1 = self._drained[-1]
        end = t1 if now is None else max(now, t1)
        start = end - DRAIN_WINDOW_S
        t0, b0 = next(((t, b) for t, b in reversed(self._drained) if t <= start), self._drained[0])
        if end - t0 < DRAIN_WINDOW_S / 2:
            return None
        return 8 * (b1 - b0) / (end - t0)

    def on_overflow(self, now: float) -> None:
        """The queue delay passed the budget (the hub skipped to the next keyframe)."""
        self.overflows += 1
        self._down(now, max(self.rung + 1, self._fitting(now=now)), "over the latency budget")

    def on_report(self, now: float, report: dict) -> None:
        """The viewer's own figures: {"fps": decoded or shown per second, "latency_ms": ...}."""
        self.report = dict(report)
        fps = report.get("fps")
        if isinstance(fps, (int, float)) and 0 < fps < REPORT_FPS_LOW * self.fps and self.rung < self.n_rungs - 1:
            self._down(now, self.rung + 1, f"the viewer decodes {fps:.0f} fps")

    # ---- the decision -----------------------------------------------------------------------
    def decide(self, now: float, queue_delay_s: float | None = None) -> int:
        """The rung this viewer should get from its next keyframe on. ``queue_delay_s``: how
        long the oldest record queued for the viewer has waited now (a standing queue by
        definition: it has not been empty for that long), which counts even when no link
        sample came lately (a send stuck behind a slow link reports nothing)."""
        if self.first_at is None:
            self.first_at = now
        if self.pinned is not None or self.n_rungs == 1:
            return self.rung
        rates = self.rates_bps()
        capacity = self.capacity_bps
        delay = max(self.delay_s, queue_delay_s or 0.0)
        if delay > DELAY_OVERUSE * self.budget_s:
            self._down(now, max(self.rung + 1, self._fitting(now=now)), f"queue delay {delay * 1e3:.0f} ms")
        elif self._just_up(now) and self.delay_s > DELAY_LOW * self.budget_s:
            self._down(now, self.rung + 1, f"the step up made a queue stand ({self.delay_s * 1e3:.0f} ms)")
        elif self._estimate_known(now) and capacity is not None and capacity < rates[self.rung] \
                and self._fitting(capacity) > self.rung:
            self._down(now, self._fitting(capacity), f"capacity {capacity / 1e6:.1f} Mbit/s")
        elif self.rung > 0 and (up := self._up_target(now, rates)) is not None:
            self._set(now, up, "up")
        return self.rung

    def _just_up(self, now: float) -> bool:
        """Whether the rung now was reached by a step up less than FAILED_PROBE_S ago."""
        return self._last_up is not None and self._last_up[1] == self.rung and now - self._last_up[0] < FAILED_PROBE_S

    def _estimate_known(self, now: float) -> bool:
        return self.estimate_bps is not None and now - self.estimate_at <= PROBE_STALE_S

    def _fitting(self, bps: float | None = None, now: float | None = None) -> int:
        """The best rung under SAFETY x ``bps`` (default: the lowest of the two estimates and
        the drain rate, what the link carries now when it is overused); the lowest when
        nothing fits."""
        if bps is None:
            known = [b for b in (self.estimate_bps, self.capacity_bps, self.drain_bps_at(now)) if b is not None]
            if not known:
                return self.rung
            bps = min(known)
        rates = self.rates_bps()
        for r in range(self.n_rungs):
            if rates[r] <= SAFETY * bps:
                return r
        return self.n_rungs - 1

    def _up_target(self, now: float, rates: list[float]) -> int | None:
        """The rung to step up to now, or None: the best rung ``capacity`` carries with the
        margin (several rungs at once when it carries them: a joiner on a fast link is at the
        top within a few keyframes), else, when no bottleneck was measured lately, a probe of
        the next rung; a rung whose probe failed lately waits its turn either way."""
        if now - self.changed_at < UP_HOLD_S or now - self.down_at < UP_HOLD_S or now - self.first_at < UP_HOLD_S:
            return None
        if self.delay_s > DELAY_LOW * self.budget_s:
            return None
        if self.report is not None and isinstance(self.report.get("fps"), (int, float)) \
                and 0 < self.report["fps"] < REPORT_FPS_LOW * self.fps:
            return None
        waited = lambda r: now - self.down_at >= self._probe_wait.get(r, 0.0)  # noqa: E731
        cap = self.capacity_bps
        if cap is not None:
            for r in range(self.rung):
                if cap >= UP_MARGIN * rates[r] and waited(r):
                    return r
        if self._estimate_known(now):
            return None  # the bottleneck was measured lately: the next rung does not fit
        # No bottleneck seen lately: the link is faster than what it gets. Probe.
        return self.rung - 1 if waited(self.rung - 1) else None

    def _down(self, now: float, to: int, why: str) -> None:
        to = min(to, self.n_rungs - 1)
        if self.pinned is not None or to <= self.rung:
            return
        if self._last_up is not None and now - self._last_up[0] < FAILED_PROBE_S and self._last_up[1] <= to - 1:
            r = self._last_up[1]  # the rung the failed probe went to
            self._probe_wait[r] = min(MAX_PROBE_WAIT_S, max(MIN_PROBE_WAIT_S, 2 * self._probe_wait.get(r, 1.0)))
        self.down_at = now
        self._set(now, to, why)

    def _set(self, now: float, to: int, why: str) -> None:
        if to == self.rung:
            return
        if to < self.rung:
            self._last_up = (now, to)
        self.switches.append(Switch(round(now, 3), self.rung, to, why))
        self.switch_count += 1
        self.rung = to
        self.changed_at = now

    def stats(self) -> dict:
        return {
            "rung": self.rung, "pinned": self.pinned, "rungs": self.n_rungs,
            "estimate_bps": None if self.estimate_bps is None else round(self.estimate_bps),
            "capacity_bps": None if self.capacity_bps is None else round(self.capacity_bps),
            "drain_bps": None if self.drain_bps is None else round(self.drain_bps),
            "queue_delay_ms": round(self.delay_s * 1e3, 1), "rtt_ms": None if self.rtt_s is None else round(self.rtt_s * 1e3, 1),
            "switches": self.switch_count, "overflows": self.overflows,
            "recent_switches": [vars(s) for s in list(self.switches)[-10:]], "report": self.report,
        }
