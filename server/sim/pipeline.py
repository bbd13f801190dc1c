"""The effect pipeline: a scene's effect list turned into the kernels one tick runs.

Theory of operation
-------------------
``Pipeline(scene)`` composes the two halves of a tick, each in the room of
its kernels and their NumPy twin:

* :class:`~flatcloud.server.sim.automaton.Automaton` (``kernels/cl/automaton.cl``,
  twin :mod:`flatcloud.server.sim.twin`): the bit-planes and Dobashi et al.
  2000's transition, growth → extinction → supply → wind, built only for the
  effects the scene asks for;
* :class:`~flatcloud.server.sim.smoothing.DeviceSmoothing` (``kernels/cl/smoothing.cl``,
  twin :mod:`flatcloud.proto.smoothing`): the ring of cld planes, spread jobs,
  and the atlas and density on demand.

:meth:`Pipeline.step` advances the automaton and pushes the new ``cld`` plane
into the smoothing history.  The continuous density and the atlas are
computed on demand (:meth:`atlas`, :meth:`density`), once per tick at most, so
a run that only needs the last atlas does not smooth every tick.

Per stage, :attr:`Pipeline.stats` counts launches (kernels and copies
enqueued), ticks skipped, and device time from profiling events
(:mod:`flatcloud.server.sim.launches`); tests read the counts, benchmarks the times.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from flatcloud.server.sim.automaton import Automaton
from flatcloud.server.sim.launches import LaunchLog, StageStats
from flatcloud.server.sim.opencl import Runtime, default_runtime
from flatcloud.server.sim.scene import Effect, Scene
from flatcloud.server.sim.smoothing import DeviceSmoothing
from flatcloud.server.sim.state import CloudState

#: Events kept before step() waits for the device: bounds host memory on long runs.
MAX_PENDING_EVENTS = 512

STAGES = ("growth", "extinction", "supply", "wind", "smoothing", "atlas", "density")

__all__ = ["MAX_PENDING_EVENTS", "STAGES", "Pipeline", "StageStats"]


class Pipeline:
    """The OpenCL simulation of one scene.  Not thread-safe: drive it from one thread."""

    def __init__(self, scene: Scene, state: CloudState | None = None, runtime: Runtime | None = None) -> None:
        self.scene = scene
        self.rt = runtime or default_runtime()
        self.queue = self.rt.queue
        self.log = LaunchLog(self.queue)
        self.stats: dict[str, StageStats] = self.log.stats
        self.tick = 0
        self.automaton = Automaton(scene, self.rt, self.log)
        self.smoothing = DeviceSmoothing(scene, self.rt, self.log, self.automaton.grid, self.automaton.plane_bytes)
        self.reset(state)

    def set_scene(self, scene: Scene) -> None:
        """Change the weather between ticks, keeping the automaton state and the tick.

        Effects, probabilities, ellipsoids and wind may change; the grid and the
        atlas depth may not (viewers hold atlases of that shape).  A change to
        the smoothing (window or on/off) restarts its history from the current
        cld.
        """
        if scene.size != self.scene.size or scene.atlas_bits != self.scene.atlas_bits:
            raise ValueError(f"a running simulation keeps its grid {list(self.scene.size)} and {self.scene.atlas_bits}-bit atlas; "
                             f"got {list(scene.size)} and {scene.atlas_bits} bits")
        self.sync()
        smoothing_changed = (scene.wants(Effect.SMOOTHING), scene.smoothing) != (self.scene.wants(Effect.SMOOTHING), self.scene.smoothing)
        self.scene = scene
        self.automaton.build(scene)
        if smoothing_changed:
            self.smoothing.build(scene)
            self.smoothing.restart(self.automaton.cld, self.tick)
        self.smoothing.invalidate()
        self.sync()

    # -- bookkeeping ----------------------------------------------------------
    def sync(self) -> None:
        """Wait for everything enqueued and book its device time."""
        self.log.sync()

    def launch_counts(self) -> dict[str, int]:
        return {name: s.launches for name, s in self.stats.items()}

    # -- state ----------------------------------------------------------------
    def reset(self, state: CloudState | None = None) -> None:
        """Start over from ``state`` (default: empty at tick 0).  Smoothing history = that state's cld."""
        state = state or CloudState.empty(self.scene.shape)
        if state.cld.shape != self.scene.shape:
            raise ValueError(f"state shape {state.cld.shape} does not match the scene grid {self.scene.shape}")
        self.sync()
        self.automaton.load(state)
        self.tick = state.tick
        self.smoothing.restart(self.automaton.cld, self.tick)
        self.sync()

    # -- checkpoints ------------------------------------------------------------
    def _buffers_to_save(self) -> dict[str, cl.Buffer]:
        return {**self.automaton.buffers(), **self.smoothing.buffers()}

    def snapshot(self) -> dict[str, np.ndarray]:
        """Everything the next ticks depend on, as host arrays: resuming from it with
        :meth:`restore` continues bit for bit (draws depend only on the tick)."""
        self.sync()
        out = {}
        for name, buf in self._buffers_to_save().items():
            host = np.empty(buf.size, np.uint8)
            cl.enqueue_copy(self.queue, host, buf)
            out[name] = host
        self.queue.finish()
        out["meta"] = np.array([self.tick, int(self.automaton.growth_active), *self.smoothing.meta(self.tick)], np.int64)
        return out

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        """Load a :meth:`snapshot` taken from a pipeline of the same scene."""
        bufs = self._buffers_to_save()
        missing = set(bufs) - set(snap)
        if missing:
            raise ValueError(f"snapshot lacks {', '.join(sorted(missing))} (taken with other smoothing settings?)")
        for name, buf in bufs.items():
            if snap[name].nbytes != buf.size:
                raise ValueError(f"snapshot {name} has {snap[name].nbytes} bytes, this pipeline needs {buf.size}")
        self.sync()
        for name, buf in bufs.items():
            cl.enqueue_copy(self.queue, buf, np.ascontiguousarray(snap[name]))
        self.queue.finish()
        tick, growth_active, published, job_start, z_done = (int(x) for x in snap["meta"])
        self.tick = tick
        self.automaton.resume(bool(growth_active))
        self.smoothing.resume(published, job_start, z_done)

    def state(self) -> CloudState:
        self.sync()
        return self.automaton.state(self.tick)

    # -- the tick -------------------------------------------------------------
    def step(self, ticks: int = 1) -> None:
        """Advance the automaton ``ticks`` ticks (enqueued; call :meth:`sync` or read a result to wait)."""
        for _ in range(ticks):
            self.automaton.step(self.tick)
            self.tick += 1
            if len(self.log.pending) > MAX_PENDING_EVENTS:
                self.sync()
            self.smoothing.push(self.automaton.cld, self.tick)

    # -- density and atlas, on demand ------------------------------------------
    def enqueue_atlas(self) -> cl.Buffer:
        """Make the device atlas current for this tick (enqueued) and return its buffer."""
        return self.smoothing.enqueue_atlas(self.automaton.cld, self.tick)

    def atlas(self) -> np.ndarray:
        """The flat 3D texture of the current tick, (rows·ny, cols·nx) uint8/uint16."""
        layout = self.scene.layout
        out = np.empty(layout.shape, layout.dtype)
        cl.enqueue_copy(self.queue, out, self.enqueue_atlas())
        self.sync()
        return out

    def cld_plane(self) -> np.ndarray:
        """The packed cloud bit-plane of the current tick, (nz, ny, nxw) uint32 (proto/bitplanes.py layout)."""
        out = np.empty(self.automaton.word_shape, np.uint32)
        cl.enqueue_copy(self.queue, out, self.automaton.cld)
        self.sync()
        return out

    def density(self) -> np.ndarray:
        """Continuous density of the current tick in [0, 1], float32 (nz, ny, nx)."""
        out = np.empty(self.scene.shape, np.float32)
        cl.enqueue_copy(self.queue, out, self.smoothing.enqueue_density(self.automaton.cld, self.tick))
        self.sync()
        return out
