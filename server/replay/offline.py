"""A recording made without a daemon (``flatcloud sim --record FILE``): the frames a live cell viewer would receive.

The simulation's ticks go through the same :class:`~flatcloud.server.serve.core.ServingCore` as the daemon's, and
the file gets what a viewer that never falls behind is sent: the Welcome, the first keyframe, one delta a tick,
and a seek point (the server's keyframe) every ``seek_every`` ticks.  Times are the weather's: one tick period
apart from the start, however fast the simulation runs, so a replay plays the weather at its rate.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

from flatcloud.proto import bitplanes
from flatcloud.proto import messages
from flatcloud.recording.format import Writer, seek_interval
from flatcloud.server.serve.core import ServingCore

CELLS = messages.Codec.CELLS


def _plane(sim):
    plane = getattr(sim, "cld_plane", None)
    return plane() if plane is not None else bitplanes.pack(sim.state().cld)    # the NumPy reference has no device plane


class OfflineRecorder:
    """Write ``sim``'s ticks (a Pipeline or the NumPy reference, at its current tick) to the open binary file ``f``."""

    def __init__(self, f, sim, source: str, seek_every: int | None = None) -> None:
        scene = sim.scene
        self.sim, self.seek_every = sim, seek_every or seek_interval(scene.tick_hz)
        self.core = ServingCore(scene, sim.tick, sim.atlas(), codecs=(CELLS,))
        if self.core.cells is None:
            raise ValueError(f"the cell codec cannot serve this scene exactly ({self.core.refusal}): nothing to record")
        self.core.push_cells(sim.tick, _plane(sim))
        self.period_ns = int(1e9 / scene.tick_hz)
        self.clock = time.time_ns()
        self.writer = Writer(f, source, "cells", self.seek_every)
        summary = self.core.summary(cells=True)
        self._scene = messages.encode(messages.SceneUpdate(sim.tick, summary))
        self._write(messages.encode(messages.Welcome(summary, self.clock // 1000, "flatcloud sim --record", codec=CELLS)))
        self._seek(self._send(None))

    def _write(self, data: bytes) -> None:
        self.writer.stream(data, messages.decode(data), self.clock)

    def _send(self, baseline: int | None) -> bytes:
        send = self.core.next_send(CELLS, baseline, self.core.tick)     # an offline run's weather never changes
        assert send is not None, "a tick was pushed"
        self._write(send.frame.data)
        return send.frame.data

    def _seek(self, keyframe: bytes) -> None:
        self.writer.seek_point(self._scene, keyframe, self.core.tick)

    def step(self) -> None:
        """One tick of the simulation, recorded."""
        sim = self.sim
        before = sim.tick
        sim.step()
        self.clock += self.period_ns
        sent = self.clock // 1000
        self.core.push(sim.tick, sim.atlas(), _plane(sim), sent_at_us=sent)
        self._send(before)
        if sim.tick % self.seek_every == 0:
            send = self.core.next_send(CELLS, None, 0)
            assert send is not None
            self._seek(send.frame.data)

    def finish(self) -> None:
        self.writer.finish()


@contextlib.contextmanager
def recording(path: str | Path, sim, source: str, seek_every: int | None = None):
    """Record ``sim`` into ``path`` while the caller steps it with the step this yields; the file is finished at the
    end, and a failed run leaves none."""
    try:
        with open(path, "wb") as f:
            rec = OfflineRecorder(f, sim, source, seek_every)
            yield rec.step
            rec.finish()
    except BaseException:
        Path(path).unlink(missing_ok=True)
        raise
