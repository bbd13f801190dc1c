"""What the service counts: ticks and their durations, connections, refusals, traffic.

One :class:`ServiceStats` per service.  The tick loop records each tick, the
viewer connections count refusals, resyncs and (when a viewer leaves) its
traffic; ``/metrics`` (``server/serve/ops.py``) and the daemon's last log line read
it.  Connected viewers keep their own counters (``connection.Viewer``) until
they leave.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass
class ServiceStats:
    ticks: int = 0
    overruns: int = 0
    tick_s: list[float] = field(default_factory=list)   # last TICK_HISTORY tick durations
    tick_s_total: float = 0.0
    last_tick_at: float = field(default_factory=time.monotonic)
    connects: int = 0
    rejected: dict[str, int] = field(default_factory=dict)   # by reason
    resyncs: int = 0
    checkpoint_failures: int = 0
    # totals of viewers that have left (connected viewers keep their own)
    bytes_sent: int = 0
    skipped: int = 0
    keyframes: int = 0

    TICK_HISTORY = 1024

    @property
    def rejections(self) -> int:
        return sum(self.rejected.values())

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def record_tick(self, seconds: float) -> None:
        self.ticks += 1
        self.tick_s_total += seconds
        self.last_tick_at = time.monotonic()
        self.tick_s.append(seconds)
        if len(self.tick_s) > self.TICK_HISTORY:
            del self.tick_s[: len(self.tick_s) - self.TICK_HISTORY]
