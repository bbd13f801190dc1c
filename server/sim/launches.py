"""What a pipeline enqueued, per stage: launch counts, work-items and device time.

The automaton (:mod:`flatcloud.server.sim.automaton`) and the smoothing
(:mod:`flatcloud.server.sim.smoothing`) enqueue through one :class:`LaunchLog`, so
a tick's launches are counted in one place; tests read the counts, benchmarks
the device times from the queue's profiling events.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl


@dataclass
class StageStats:
    launches: int = 0   # kernels and copies enqueued that perform the stage (a fused kernel counts in each of its stages)
    skipped: int = 0    # ticks on which the stage was built but had nothing to do
    work_items: int = 0  # kernel work-items launched (cells or words): the work, independent of timing
    device_s: float = 0.0

    def as_dict(self) -> dict:
        return {"launches": self.launches, "skipped": self.skipped, "work_items": self.work_items, "device_ms": self.device_s * 1e3}


class LaunchLog:
    """Kernels and copies enqueued on one profiling queue, booked per stage until :meth:`sync`."""

    def __init__(self, queue: cl.CommandQueue) -> None:
        self.queue = queue
        self.stats: dict[str, StageStats] = {}
        self.pending: list[tuple[str, cl.Event]] = []
        self.keep: list[np.ndarray] = []     # host arrays of in-flight non-blocking copies

    def stage(self, name: str) -> StageStats:
        """The stats of a stage, created (zero) the first time a stage is built."""
        return self.stats.setdefault(name, StageStats())

    def launch(self, stage: str, kernel, global_size, *args, offset=None, also=()) -> None:
        """Enqueue ``kernel`` for ``stage``; a fused kernel names in ``also`` the stages it performs
        besides, each of which counts the launch too (its device time and work-items go to ``stage``)."""
        ev = kernel(self.queue, global_size, None, *args, global_offset=offset)
        self.pending.append((stage, ev))
        self.stats[stage].launches += 1
        self.stats[stage].work_items += int(np.prod(global_size))
        for other in also:
            self.stats[other].launches += 1

    def copy(self, stage: str, dst, src, **kw) -> None:
        ev = cl.enqueue_copy(self.queue, dst, src, **kw)
        self.pending.append((stage, ev))
        self.stats[stage].launches += 1

    def sync(self) -> None:
        """Wait for everything enqueued and book its device time."""
        self.queue.finish()
        for stage, ev in self.pending:
            self.stats[stage].device_s += (ev.profile.end - ev.profile.start) * 1e-9
        self.pending.clear()
        self.keep.clear()
