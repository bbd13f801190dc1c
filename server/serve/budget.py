"""Per-connection budgets: what one viewer may cost the server, and how often it may make it log.

A :class:`TokenBucket` allows a sustained rate with a burst on top; a
connection holds one for messages, one for bytes and one for weather changes
(proto/limits.py names the numbers).  Going over a budget is not queued or
slowed down: the connection is told why and closed, so one client can never
take the event loop, and with it the tick, away from everyone else.

:class:`LogBudget` keeps a flooding peer from flooding the log: per key, a
few lines per window, then one line saying how many were suppressed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable


class TokenBucket:
    """``rate`` units per second sustained, ``burst`` at once; :meth:`take` says whether ``n`` more fit."""

    __slots__ = ("rate", "burst", "_level", "_at", "_clock")

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (rate > 0 and burst >= 1):
            raise ValueError(f"a budget needs rate > 0 and burst >= 1, got rate {rate}, burst {burst}")
        self.rate, self.burst, self._clock = float(rate), float(burst), clock
        self._level = float(burst)
        self._at = clock()

    def take(self, n: float = 1.0) -> bool:
        now = self._clock()
        self._level = min(self.burst, self._level + (now - self._at) * self.rate)
        self._at = now
        if n > self._level:
            return False
        self._level -= n
        return True


class KeyedBuckets:
    """One :class:`TokenBucket` per key (a peer's address), at most ``keys`` remembered: the least recently used is
    forgotten first, so a flood of addresses costs bounded memory (a forgotten key starts with a full burst)."""

    def __init__(self, rate: float, burst: float, keys: int, clock: Callable[[], float] = time.monotonic) -> None:
        from collections import OrderedDict

        self.rate, self.burst, self.keys, self._clock = rate, burst, keys, clock
        self._buckets: OrderedDict[str, TokenBucket] = OrderedDict()

    def take(self, key: str, n: float = 1.0) -> bool:
        bucket = self._buckets.pop(key, None) or TokenBucket(self.rate, self.burst, self._clock)
        self._buckets[key] = bucket
        while len(self._buckets) > self.keys:
            self._buckets.popitem(last=False)
        return bucket.take(n)


class LogBudget:
    """At most ``lines`` log lines per ``window_s`` for each key; then one line with the count suppressed."""

    def __init__(self, logger: logging.Logger, lines: int = 5, window_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic, level: int = logging.INFO) -> None:
        self.log, self.lines, self.window_s, self._clock, self.level = logger, lines, window_s, clock, level
        self._windows: dict[str, tuple[float, int, int]] = {}   # key -> (window start, lines logged, suppressed)

    def info(self, key: str, msg: str, *args) -> None:
        now = self._clock()
        start, logged, suppressed = self._windows.get(key, (now, 0, 0))
        if now - start >= self.window_s:
            if suppressed:
                self.log.log(self.level, "(%d more %r lines suppressed in the last %.0f s)", suppressed, key, now - start)
            start, logged, suppressed = now, 0, 0
        if logged < self.lines:
            self.log.log(self.level, msg, *args)
            logged += 1
        else:
            suppressed += 1
        self._windows[key] = (start, logged, suppressed)

    def flush(self) -> None:
        """Say what was suppressed (e.g. when the connection closes)."""
        for key, (start, _, suppressed) in self._windows.items():
            if suppressed:
                self.log.log(self.level, "(%d more %r lines suppressed in the last %.0f s)", suppressed, key, self._clock() - start)
        self._windows.clear()


def printable(text: str, limit: int = 200) -> str:
    """Peer-given text made safe for one log line: control characters (newlines included) escaped, length bounded."""
    out = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text[:limit])
    return out + ("…" if len(text) > limit else "")
