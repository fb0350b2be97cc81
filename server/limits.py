"""Rate limits and repeated-error logging.

- :class:`TokenBucket` -- ``rate`` events per second with bursts of ``burst``.
- :class:`KeyedBuckets` -- one bucket per key (a client address, a stream), forgetting idle keys.
- :class:`LogLimiter` -- at most ``burst`` log lines per key per ``interval`` seconds; the next
  line that passes says how many were suppressed (a flood must not fill the log).
"""
from __future__ import annotations

import logging
import time


class TokenBucket:
    def __init__(self, rate: float, burst: float):
        self.rate = float(rate)
        self.burst = float(burst)
        self.tokens = float(burst)
        self.t = time.monotonic()

    def allow(self, cost: float = 1.0) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= cost:
            self.tokens -= cost
            return True
        return False

    def retry_after(self, cost: float = 1.0) -> float:
        return max(0.0, (cost - self.tokens) / self.rate) if self.rate > 0 else 60.0


class KeyedBuckets:
    def __init__(self, rate: float, burst: float, max_keys: int = 4096):
        self.rate, self.burst, self.max_keys = rate, burst, max_keys
        self.buckets: dict[str, TokenBucket] = {}

    def get(self, key: str) -> TokenBucket:
        b = self.buckets.get(key)
        if b is None:
            if len(self.buckets) >= self.max_keys:  # drop full (idle) buckets first: bounded memory
                for k in [k for k, v in self.buckets.items() if v.allow(0) and v.tokens >= v.burst]:
                    del self.buckets[k]
                if len(self.buckets) >= self.max_keys:
                    self.buckets.clear()
            b = self.buckets[key] = TokenBucket(self.rate, self.burst)
        return b

    def allow(self, key: str) -> bool:
        return self.get(key).allow()


class LogLimiter:
    def __init__(self, logger: logging.Logger, burst: int = 5, interval: float = 10.0):
        self.log = logger
        self.burst = burst
        self.interval = interval
        self._seen: dict[str, list] = {}  # key -> [window start, lines in window, suppressed]

    def __call__(self, level: int, key: str, msg: str, kv: dict | None = None, exc_info=None) -> bool:
        now = time.monotonic()
        w = self._seen.get(key)
        if w is None or now - w[0] > self.interval:
            if len(self._seen) > 1024:
                self._seen.clear()
            w = self._seen[key] = [now, 0, w[2] if w else 0]
        if w[1] >= self.burst:
            w[2] += 1
            return False
        w[1] += 1
        kv = dict(kv or {})
        if w[2]:
            kv["suppressed"] = w[2]
            w[2] = 0
        self.log.log(level, msg, exc_info=exc_info, extra={"kv": kv})
        return True
