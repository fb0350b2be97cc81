"""Background tasks that never die silently.

``spawn(coro, name=..., on_error=...)`` is ``loop.create_task`` that keeps a reference to the
task until it ends (the event loop only holds weak ones: an unreferenced task can be
garbage-collected mid-flight) and logs any exception it ends with, then calls
``on_error(exc)`` so the owner can mark itself failed (e.g. a stream's API state).

``limit_loop_errors(loop)``: the event loop's own reports (a library's task that failed and
was never awaited, say aiortc's per-connection tasks) go through a LogLimiter: a flood of
the same error logs a few tracebacks and a count, not tens of thousands.
"""
from __future__ import annotations

import asyncio
import logging
from typing import Callable, Coroutine

from .limits import LogLimiter

log = logging.getLogger("tele360.server")

_running: set[asyncio.Task] = set()


def spawn(coro: Coroutine, *, name: str, on_error: Callable[[BaseException], None] | None = None) -> asyncio.Task:
    task = asyncio.get_running_loop().create_task(coro, name=name)
    _running.add(task)

    def done(t: asyncio.Task) -> None:
        _running.discard(t)
        if t.cancelled():
            return
        exc = t.exception()
        if exc is None:
            return
        log.error("background task failed", exc_info=exc, extra={"kv": {"task": name, "error": f"{type(exc).__name__}: {exc}"}})
        if on_error is not None:
            try:
                on_error(exc)
            except Exception:  # noqa: BLE001 - the report must not raise in the loop's callback
                log.exception("background task failure handler failed", extra={"kv": {"task": name}})

    task.add_done_callback(done)
    return task


def running() -> int:
    """Tasks started through spawn() that have not ended (tests and /api/server report it)."""
    return len(_running)


def limit_loop_errors(loop: asyncio.AbstractEventLoop, burst: int = 5, interval: float = 10.0) -> LogLimiter:
    limiter = LogLimiter(log, burst, interval)

    def handler(loop, context: dict) -> None:
        exc = context.get("exception")
        msg = context.get("message") or "unhandled exception in the event loop"
        key = f"loop:{msg}:{type(exc).__name__ if exc else ''}"
        limiter(logging.ERROR, key, f"event loop: {msg}",
                {"error": f"{type(exc).__name__}: {exc}" if exc else None}, exc_info=exc)

    loop.set_exception_handler(handler)
    return limiter
