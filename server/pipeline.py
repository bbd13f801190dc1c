"""The effect pipeline: a scene's effect list turned into the kernels one tick runs.

Theory of operation
-------------------
``Pipeline(scene)`` builds a list of stages from the effects the scene asks
for; an effect that is off (or can do nothing, e.g. supply with every
probability 0) builds no program and enqueues nothing.  :meth:`Pipeline.step`
advances the automaton (growth → extinction → supply → wind, DESIGN.md) and
pushes the new ``cld`` plane into the smoothing history.  The continuous
density and the atlas are computed on demand (:meth:`atlas`, :meth:`density`),
once per tick at most, so a run that only needs the last atlas does not smooth
every tick.

Per stage, :attr:`Pipeline.stats` counts launches (kernels and copies
enqueued), ticks skipped, and device time from profiling events; tests read
the counts, benchmarks the times.

Growth stops paying once the automaton reaches its fixed point: with no act
bit left and no act supply possible, growth is the identity (hum' = hum,
cld' = cld, act' = 0), so the kernel flags whether any act' bit was produced
and the host drops growth from later ticks until :meth:`reset`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from flatcloud.server import bitplanes
from flatcloud.server.opencl import Runtime, default_runtime
from flatcloud.server.rng import Purpose, tick_keys
from flatcloud.server.scene import Effect, Scene
from flatcloud.server.state import CloudState

#: Events kept before step() waits for the device: bounds host memory on long runs.
MAX_PENDING_EVENTS = 512

STAGES = ("growth", "extinction", "supply", "wind", "smoothing", "atlas", "density")


@dataclass
class StageStats:
    launches: int = 0   # kernels and copies enqueued
    skipped: int = 0    # ticks on which the stage was built but had nothing to do
    work_items: int = 0  # kernel work-items launched (cells or words): the work, independent of timing
    device_s: float = 0.0

    def as_dict(self) -> dict:
        return {"launches": self.launches, "skipped": self.skipped, "work_items": self.work_items, "device_ms": self.device_s * 1e3}


def _nonzero_box(thr: np.ndarray):
    """Launch ranges covering every cell with a non-zero threshold, or None.

    Returns ((offset, size) in cells, (offset, size) in words), both as (x, y, z);
    the x range is widened to whole words so supply_apply reads only bytes that
    supply_draw wrote this tick.
    """
    nz_idx = [np.flatnonzero(thr.any(axis=tuple(a for a in range(3) if a != axis))) for axis in range(3)]
    if any(len(ix) == 0 for ix in nz_idx):
        return None
    (k0, k1), (j0, j1), (i0, i1) = ((ix[0], ix[-1] + 1) for ix in nz_idx)
    w0, w1 = i0 // 32, -(-i1 // 32)
    i0, i1 = 32 * w0, min(thr.shape[2], 32 * w1)
    return ((i0, j0, k0), (i1 - i0, j1 - j0, k1 - k0)), ((w0, j0, k0), (w1 - w0, j1 - j0, k1 - k0))


class Pipeline:
    """The OpenCL simulation of one scene.  Not thread-safe: drive it from one thread."""

    def __init__(self, scene: Scene, state: CloudState | None = None, runtime: Runtime | None = None) -> None:
        self.scene = scene
        self.rt = runtime or default_runtime()
        self.queue = self.rt.queue
        self.stats: dict[str, StageStats] = {}
        self._pending: list[tuple[str, cl.Event]] = []
        self._keep: list[np.ndarray] = []     # host arrays of in-flight non-blocking copies
        self._build()
        self.reset(state)

    # -- construction ---------------------------------------------------------
    def _build(self) -> None:
        sc, rt = self.scene, self.rt
        nxw = bitplanes.words_per_row(sc.nx)
        self.grid = dict(NX=sc.nx, NY=sc.ny, NZ=sc.nz, NXW=nxw, LAST_MASK=f"{bitplanes.last_word_mask(sc.nx):#x}u")
        self.word_shape = (sc.nz, sc.ny, nxw)
        self.plane_bytes = sc.nz * sc.ny * nxw * 4
        self.planes = [rt.buffer(self.plane_bytes) for _ in range(3)]   # hum, act, cld at the current tick
        self.spare = None
        layout = sc.layout
        self.atlas_buf = rt.upload(np.zeros(layout.shape, layout.dtype))   # tiles past nz stay 0
        self.density_buf = None
        self._build_automaton()
        self._build_smoothing()

    def _build_automaton(self) -> None:
        """Kernels and per-cell thresholds of the automaton effects the scene asks for."""
        sc, rt = self.scene, self.rt
        thr_ext, thr_hum, thr_act = sc.thresholds()
        self.growth = self.extinction = self.supply = self.wind = None
        if (sc.wants(Effect.GROWTH) or sc.wind_moves()) and self.spare is None:
            self.spare = [rt.buffer(self.plane_bytes) for _ in range(3)]
        automaton = None
        if sc.wants(Effect.GROWTH) or sc.wants(Effect.EXTINCTION) or sc.wants(Effect.SUPPLY) or sc.wind_moves():
            automaton = rt.kernels("automaton.cl", self.grid)
        if sc.wants(Effect.GROWTH):
            self.growth = automaton["growth"]
            self.act_any = rt.upload(np.zeros(1, np.int32))
            self._act_any_host = np.zeros(1, np.int32)
        if sc.wants(Effect.EXTINCTION) and thr_ext.any():
            self.extinction = automaton["extinction"]
            self.thr_ext = rt.upload(thr_ext)
        self.supplies = []   # (plane index, thresholds, purpose, draw range, word range) per supplied variable
        if sc.wants(Effect.SUPPLY):
            for plane, thr, purpose in ((0, thr_hum, Purpose.SUPPLY_HUM), (1, thr_act, Purpose.SUPPLY_ACT)):
                box = _nonzero_box(thr)
                if box is not None:
                    self.supplies.append((plane, rt.upload(thr), purpose, *box))
            if self.supplies:
                self.supply = automaton
                self.hits = rt.upload(np.zeros(sc.cells, np.uint8))
        if sc.wind_moves():
            self.wind = automaton["wind"]
            self.shifts = rt.buffer(4 * sc.nz)
        for name, built in (("growth", self.growth), ("extinction", self.extinction), ("supply", self.supply), ("wind", self.wind)):
            if built is not None:
                self.stats.setdefault(name, StageStats())
        self.growth_active = self.growth is not None
        self._act_any_read = None

    def _build_smoothing(self) -> None:
        sc, rt = self.scene, self.rt
        layout = sc.layout
        atlas_defines = dict(self.grid, COLS=layout.cols, ATLAS_T="uchar" if layout.bits == 8 else "ushort", ATLAS_MAX=f"{layout.max_value}u")
        self.ring_len = self.spread = 1
        self.smoothing = sc.wants(Effect.SMOOTHING)
        if self.smoothing:
            sm = sc.smoothing
            total = sm.total_weight()
            self.total_weight = total
            sum_t, sum_size = ("ushort", 2) if total < 1 << 16 else ("uint", 4)
            snap_t, self.snap_size = ("ushort", 2) if total * sm.spread < 1 << 16 else ("uint", 4)
            self.smooth_k = rt.kernels("smoothing.cl", dict(
                atlas_defines, RADIUS=sm.radius, FRAMES=sm.frames, RING=sm.history, SPREAD=sm.spread,
                SUM_T=sum_t, SNAP_T=snap_t, TOTAL_WEIGHT=f"{total}UL",
                WS_INIT="{" + ",".join(map(str, sm.spatial_weights())) + "}",
                WT_INIT="{" + ",".join(map(str, sm.temporal_weights())) + "}",
            ))
            self.ring_len, self.spread = sm.history, sm.spread
            self.ring = rt.buffer(self.plane_bytes * self.ring_len)
            if self.spread > 1:
                self.snapshots = [rt.buffer(self.snap_size * sc.cells) for _ in range(3)]   # older, newer, in progress
            self.sums = (rt.buffer(sc.cells * sum_size), rt.buffer(sc.cells * sum_size))
            self.stats.setdefault("smoothing", StageStats())
        else:
            self.smooth_k = rt.kernels("smoothing.cl", atlas_defines)
        self.stats.setdefault("atlas", StageStats())
        self.stats.setdefault("density", StageStats())

    def _restart_smoothing_history(self) -> None:
        """The smoothing history (and spread snapshots) start over as the current cld."""
        if self.smoothing:
            for slot in range(self.ring_len):
                cl.enqueue_copy(self.queue, self.ring, self.planes[2], dst_offset=slot * self.plane_bytes, byte_count=self.plane_bytes)
            if self.spread > 1:
                # both finished snapshots start as the current density
                self._smooth_slab(0, self.scene.nz, self.tick, into=self.snapshots[1], z_range=(0, self.scene.nz))
                cl.enqueue_copy(self.queue, self.snapshots[0], self.snapshots[1])
                self._published_tick, self._job = self.tick, None
        self._atlas_tick = self._smoothed_tick = None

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
        self._build_automaton()
        if smoothing_changed:
            self._build_smoothing()
            self._restart_smoothing_history()
        self._atlas_tick = self._smoothed_tick = None
        self.sync()

    # -- bookkeeping ----------------------------------------------------------
    def _launch(self, stage: str, kernel, global_size, *args, offset=None) -> None:
        ev = kernel(self.queue, global_size, None, *args, global_offset=offset)
        self._pending.append((stage, ev))
        self.stats[stage].launches += 1
        self.stats[stage].work_items += int(np.prod(global_size))

    def _copy(self, stage: str, dst, src, **kw) -> None:
        ev = cl.enqueue_copy(self.queue, dst, src, **kw)
        self._pending.append((stage, ev))
        self.stats[stage].launches += 1

    def sync(self) -> None:
        """Wait for everything enqueued and book its device time."""
        self.queue.finish()
        for stage, ev in self._pending:
            self.stats[stage].device_s += (ev.profile.end - ev.profile.start) * 1e-9
        self._pending.clear()
        self._keep.clear()

    def tick_traffic(self, cloud_cells: int) -> dict[str, int]:
        """Bytes a full tick (step + atlas) must move, per stage: each buffer its kernels
        read or write, counted once.  Dividing by copy bandwidth gives the floor."""
        sc, P = self.scene, self.plane_bytes
        traffic = {}
        if self.growth is not None and self.growth_active:
            traffic["growth"] = 6 * P                       # read hum, act, cld; write all three
        if self.extinction is not None:
            traffic["extinction"] = 2 * P + 4 * cloud_cells  # cld in place; thresholds where clouds are
        if self.supplies:
            traffic["supply"] = sum(6 * int(np.prod(cells)) + 8 * int(np.prod(words))
                                    for _, _, _, (_, cells), (_, words) in self.supplies)
        if self.wind is not None:
            traffic["wind"] = 6 * P
        atlas_bytes = sc.layout.shape[0] * sc.layout.shape[1] * sc.layout.dtype.itemsize
        if self.smoothing:
            s = sc.cells * (2 if self.total_weight < 1 << 16 else 4)
            passes = sc.smoothing.frames * P + 5 * s + s   # t, x, y and z passes
            if self.spread > 1:   # a 1/spread share of the passes, z into integer sums, then the blend
                traffic["smoothing"] = 2 * P + (passes + self.snap_size * sc.cells) // self.spread
                traffic["atlas"] = 2 * self.snap_size * sc.cells + atlas_bytes
            else:
                traffic["smoothing"] = 2 * P + passes - s
                traffic["atlas"] = s + atlas_bytes
        else:
            traffic["atlas"] = P + atlas_bytes
        return traffic

    def launch_counts(self) -> dict[str, int]:
        return {name: s.launches for name, s in self.stats.items()}

    # -- state ----------------------------------------------------------------
    def reset(self, state: CloudState | None = None) -> None:
        """Start over from ``state`` (default: empty at tick 0).  Smoothing history = that state's cld."""
        state = state or CloudState.empty(self.scene.shape)
        if state.cld.shape != self.scene.shape:
            raise ValueError(f"state shape {state.cld.shape} does not match the scene grid {self.scene.shape}")
        self.sync()
        for buf, field in zip(self.planes, (state.hum, state.act, state.cld)):
            cl.enqueue_copy(self.queue, buf, bitplanes.pack(field))
        self.tick = state.tick
        self._restart_smoothing_history()
        self.sync()
        self.growth_active = self.growth is not None
        self._act_any_read = None

    # -- checkpoints ------------------------------------------------------------
    def _buffers_to_save(self) -> dict[str, cl.Buffer]:
        bufs = {"hum": self.planes[0], "act": self.planes[1], "cld": self.planes[2]}
        if self.smoothing:
            bufs["ring"] = self.ring
            if self.spread > 1:
                bufs.update(snap_older=self.snapshots[0], snap_newer=self.snapshots[1], snap_fresh=self.snapshots[2],
                            sums_a=self.sums[0], sums_b=self.sums[1])
        return bufs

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
        job = getattr(self, "_job", None)
        out["meta"] = np.array([self.tick, int(self.growth_active), getattr(self, "_published_tick", self.tick),
                                -1 if job is None else job["start"], -1 if job is None else job["z_done"]], np.int64)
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
        self.growth_active = bool(growth_active) and self.growth is not None
        self._act_any_read = None
        self._published_tick = published
        self._job = None if job_start < 0 else {"start": job_start, "z_done": z_done}
        self._atlas_tick = self._smoothed_tick = None

    def state(self) -> CloudState:
        self.sync()
        fields = []
        for buf in self.planes:
            words = np.empty(self.word_shape, np.uint32)
            cl.enqueue_copy(self.queue, words, buf)
            fields.append(bitplanes.unpack(words, self.scene.nx))
        return CloudState(*fields, tick=self.tick)

    # -- the tick -------------------------------------------------------------
    def _swap(self) -> None:
        self.planes, self.spare = self.spare, self.planes

    def _check_fixed_point(self) -> None:
        if self._act_any_read is None:
            return
        event, tag = self._act_any_read
        event.wait()
        self._act_any_read = None
        if self._act_any_host[0] != tag:
            self.growth_active = False   # no act anywhere and none can be supplied: growth is the identity

    def step(self, ticks: int = 1) -> None:
        """Advance the automaton ``ticks`` ticks (enqueued; call :meth:`sync` or read a result to wait)."""
        sc = self.scene
        words = self.word_shape[::-1]   # global size (nxw, ny, nz)
        for _ in range(ticks):
            t = self.tick
            self._check_fixed_point()
            if self.growth is not None:
                if self.growth_active:
                    tag = t % ((1 << 31) - 1) + 1   # never 0, the flag's initial value
                    self._launch("growth", self.growth, words, *self.planes, *self.spare, self.act_any, np.int32(tag))
                    self._swap()
                    if not sc.act_supply_possible():
                        ev = cl.enqueue_copy(self.queue, self._act_any_host, self.act_any, is_blocking=False)
                        self._act_any_read = (ev, tag)
                else:
                    self.stats["growth"].skipped += 1
            if self.extinction is not None:
                self._launch("extinction", self.extinction, words, self.planes[2], self.thr_ext,
                             *map(np.uint32, tick_keys(sc.seed, t, Purpose.EXTINCTION)))
            for plane, thr, purpose, (cell_offset, cell_size), (word_offset, word_size) in self.supplies:
                self._launch("supply", self.supply["supply_draw"], cell_size, thr, self.hits,
                             *map(np.uint32, tick_keys(sc.seed, t, purpose)), offset=cell_offset)
                self._launch("supply", self.supply["supply_apply"], word_size, self.planes[plane], self.hits, offset=word_offset)
            if self.wind is not None:
                shifts = sc.wind_shifts(t)
                if shifts.any():
                    self._keep.append(shifts)
                    self._copy("wind", self.shifts, shifts, is_blocking=False)
                    self._launch("wind", self.wind, words, *self.planes, *self.spare, self.shifts)
                    self._swap()
                else:
                    self.stats["wind"].skipped += 1
            self.tick = t + 1
            if len(self._pending) > MAX_PENDING_EVENTS:
                self.sync()
            if self.smoothing:
                slot = self.tick % self.ring_len
                self._copy("smoothing", self.ring, self.planes[2], dst_offset=slot * self.plane_bytes, byte_count=self.plane_bytes)
                if self.spread > 1:
                    self._advance_spread()

    # -- smoothing ------------------------------------------------------------
    def _smooth_slab(self, k0: int, k1: int, snapshot_tick: int, into=None, z_range=None) -> None:
        """t, x and y passes over layers [k0, k1) of the snapshot at ``snapshot_tick`` into
        ``sums[0]``; then, if ``z_range`` is given, the z pass over it into ``into``."""
        nx, ny = self.scene.nx, self.scene.ny
        launch, stage = self._launch, "smoothing"
        a, b = self.sums
        if k1 > k0:
            slab, offset = (nx, ny, k1 - k0), (0, 0, k0)
            launch(stage, self.smooth_k["smooth_t"], slab, self.ring, a, np.uint32(snapshot_tick % self.ring_len), offset=offset)
            launch(stage, self.smooth_k["smooth_x"], slab, a, b, offset=offset)
            launch(stage, self.smooth_k["smooth_y"], slab, b, a, offset=offset)
        if z_range is not None and z_range[1] > z_range[0]:
            launch(stage, self.smooth_k["smooth_z_sums"], (nx, ny, z_range[1] - z_range[0]), a, into, offset=(0, 0, z_range[0]))

    def _advance_spread(self) -> None:
        """One tick's share of a spread smoothing job.

        A job starts at every tick t that is a multiple of ``spread`` and smooths
        the snapshot of tick t in ``spread`` slabs of layers, one per tick; the
        z pass of a layer runs once the y pass has reached ``radius`` layers
        above it.  On the job's last tick the result becomes the newer snapshot.
        """
        n, nz, r = self.spread, self.scene.nz, self.scene.smoothing.radius
        if self.tick % n == 0:
            self._job = {"start": self.tick, "z_done": 0}
        if self._job is None:
            return
        start, m = self._job["start"], self.tick - self._job["start"]
        k0, k1 = m * nz // n, (m + 1) * nz // n
        z_end = nz if m == n - 1 else max(self._job["z_done"], min(nz, k1 - r))
        self._smooth_slab(k0, k1, start, into=self.snapshots[2], z_range=(self._job["z_done"], z_end))
        self._job["z_done"] = z_end
        if m == n - 1:
            older, newer, fresh = self.snapshots
            self.snapshots = [newer, fresh, older]
            self._published_tick, self._job = self.tick, None

    def _blend_phase(self) -> np.uint32:
        return np.uint32(min(self.tick - self._published_tick, self.spread - 1))

    def _smooth(self) -> None:
        """Temporal, x and y passes of the current tick into ``sums[0]``, once per tick."""
        if self._smoothed_tick == self.tick:
            return
        self._smoothed_tick = self.tick
        self._smooth_slab(0, self.scene.nz, self.tick)

    # -- density and atlas, on demand ------------------------------------------
    def enqueue_atlas(self) -> cl.Buffer:
        """Make the device atlas current for this tick (enqueued) and return its buffer."""
        if self._atlas_tick != self.tick:
            cells = self.scene.shape[::-1]
            if self.smoothing and self.spread > 1:
                self._launch("atlas", self.smooth_k["blend_atlas"], cells, *self.snapshots[:2], self.atlas_buf, self._blend_phase())
            elif self.smoothing:
                self._smooth()
                self._launch("atlas", self.smooth_k["smooth_z_atlas"], cells, self.sums[0], self.atlas_buf)
            else:
                self._launch("atlas", self.smooth_k["atlas_from_bits"], cells, self.planes[2], self.atlas_buf)
            self._atlas_tick = self.tick
        return self.atlas_buf

    def atlas(self) -> np.ndarray:
        """The flat 3D texture of the current tick, (rows·ny, cols·nx) uint8/uint16."""
        layout = self.scene.layout
        out = np.empty(layout.shape, layout.dtype)
        cl.enqueue_copy(self.queue, out, self.enqueue_atlas())
        self.sync()
        return out

    def density(self) -> np.ndarray:
        """Continuous density of the current tick in [0, 1], float32 (nz, ny, nx)."""
        sc = self.scene
        if self.density_buf is None:
            self.density_buf = self.rt.buffer(4 * sc.cells)
        cells = sc.shape[::-1]
        if self.smoothing and self.spread > 1:
            self._launch("density", self.smooth_k["blend_density"], cells, *self.snapshots[:2], self.density_buf,
                         self._blend_phase(), np.float32(1.0 / (self.total_weight * self.spread)))
        elif self.smoothing:
            self._smooth()
            self._launch("density", self.smooth_k["smooth_z_density"], cells, self.sums[0], self.density_buf,
                         np.float32(1.0 / self.total_weight))
        else:
            self._launch("density", self.smooth_k["density_from_bits"], cells, self.planes[2], self.density_buf)
        out = np.empty(sc.shape, np.float32)
        cl.enqueue_copy(self.queue, out, self.density_buf)
        self.sync()
        return out
