"""The smoothing on the device: cld planes to the atlas and the density (``kernels/cl/smoothing.cl``).

Theory of operation
-------------------
:meth:`DeviceSmoothing.push` copies each tick's cld plane into a ring of the
last ``history`` planes; that is all a tick costs unless someone asks for the
atlas or the density.  :meth:`DeviceSmoothing.enqueue_atlas` and
:meth:`DeviceSmoothing.enqueue_density` then run the temporal, x and y passes
into integer sums (once per tick at most, shared by both) and the z pass
straight into the atlas (quantised in integers) or the float density.

With ``spread = N > 1`` a spread job starts at every tick that is a multiple
of N and smooths that tick's snapshot one slab of layers per tick
(:meth:`DeviceSmoothing._advance_spread`); the atlas blends the last two
finished snapshots.  Without the smoothing effect the atlas is the cld bits.

The temporal pass runs as a "swar" kernel (the default) where it can: 2 or 4
cells' sums in one 32-bit word per work-item, in the layout of the per-cell
sums the x pass reads (:func:`swar_lanes` says when); ``FLATCLOUD_SMOOTHING=cell``
picks the per-cell kernel and the quantisation by division (the benchmark
compares both in one run).

NumPy twin: :mod:`flatcloud.proto.smoothing` (``smoothing_sums``, ``quantise``,
``density_from_sums``, ``SmoothingHistory``), the very code a viewer runs;
tested bit for bit in tests/server/sim/test_kernels.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from flatcloud.proto.smoothing import Smoothing, quantise_multiplier
from flatcloud.server.sim.launches import LaunchLog
from flatcloud.server.sim.opencl import Runtime, kernel_variant
from flatcloud.server.sim.scene import Effect, Scene


#: The smoothing's kernel variants, the first the default; ``FLATCLOUD_SMOOTHING`` picks one.
SMOOTHING_VARIANTS = ("swar", "cell")
SMOOTHING_VARIANT_ENV = "FLATCLOUD_SMOOTHING"


def smoothing_variant() -> str:
    """The kernel variant named by ``FLATCLOUD_SMOOTHING`` (default: the first of :data:`SMOOTHING_VARIANTS`)."""
    return kernel_variant(SMOOTHING_VARIANT_ENV, SMOOTHING_VARIANTS, "a smoothing")


def swar_lanes(nx: int, sum_size: int, little_endian: bool, variant: str = "swar") -> int:
    """Cells per 32-bit word in the swar temporal pass, or 1 for the per-cell kernel: a word holds
    4 // sum_size sums, rows must be whole words (nx a multiple of the lanes), and the word's
    lanes are the sums array's elements only on a little-endian device."""
    lanes = 4 // sum_size if sum_size in (1, 2) else 1
    if variant != "swar" or lanes == 1 or nx % lanes or not little_endian:
        return 1
    return lanes


@dataclass
class SpreadJob:
    """The spread smoothing of the snapshot of tick ``start``: layers [0, z_done) have had their z pass."""

    start: int
    z_done: int = 0


class DeviceSmoothing:
    """The smoothing ring, spread jobs, atlas and density buffers of one grid."""

    def __init__(self, scene: Scene, runtime: Runtime, log: LaunchLog, grid: dict, plane_bytes: int) -> None:
        self.rt, self.log, self.queue = runtime, log, runtime.queue
        self.grid, self.plane_bytes = grid, plane_bytes
        self.shape, self.cells = scene.shape, scene.cells
        self.layout = scene.layout
        self.atlas_buf = runtime.upload(np.zeros(self.layout.shape, self.layout.dtype))   # tiles past nz stay 0
        self.density_buf: cl.Buffer | None = None       # allocated the first time the density is asked for
        self.window: Smoothing | None = None            # None: the scene does not smooth
        self.kernels: dict[str, cl.Kernel] = {}      # build() makes them
        self.total_weight = 1
        self.ring_len = self.spread = 1
        self.snap_size = 0                              # bytes per cell of a finished spread snapshot
        self.sum_size = 0                               # bytes per cell of the sums between passes
        self.lanes = 1                                  # sums per word of the swar temporal pass (1: per-cell kernel)
        self.ring: cl.Buffer | None = None
        self.sums: tuple[cl.Buffer, cl.Buffer] | None = None
        self.snapshots: list[cl.Buffer] | None = None   # spread: older, newer, in progress
        self.published_tick = 0                         # spread: tick the newer snapshot was finished
        self.job: SpreadJob | None = None
        self._atlas_tick: int | None = None
        self._smoothed_tick: int | None = None
        self.build(scene)

    @property
    def enabled(self) -> bool:
        return self.window is not None

    # build() makes the ring and sums of a smoothing scene, the snapshots of one with spread > 1:
    # what only those paths use, asserted there
    def _ring(self) -> cl.Buffer:
        assert self.ring is not None, "only a smoothing scene uses the ring"
        return self.ring

    def _sums(self) -> tuple[cl.Buffer, cl.Buffer]:
        assert self.sums is not None, "only a smoothing scene uses the sums"
        return self.sums

    def _snapshots(self) -> list[cl.Buffer]:
        assert self.snapshots is not None, "only a spread window uses the snapshots"
        return self.snapshots

    def build(self, scene: Scene) -> None:
        """The programs and buffers of ``scene``'s smoothing (same grid and atlas); call :meth:`restart` next."""
        rt, layout = self.rt, self.layout
        atlas_defines = dict(self.grid, COLS=layout.cols, ATLAS_T="uchar" if layout.bits == 8 else "ushort", ATLAS_MAX=f"{layout.max_value}u")
        self.window = scene.smoothing if scene.wants(Effect.SMOOTHING) else None
        self.total_weight, self.ring_len, self.spread, self.snap_size, self.sum_size = 1, 1, 1, 0, 0
        self.lanes = 1
        self.ring = self.sums = self.snapshots = None
        self.job = None
        if self.window is not None:
            sm = self.window
            total = sm.total_weight()
            self.total_weight = total
            # the sums between passes: the narrowest type that holds the total (memory traffic is
            # most of the smoothing's cost); a spread job's sums are checkpointed, so they keep 16 bits
            sum_t, sum_size = ("uchar", 1) if total < 1 << 8 and sm.spread == 1 else ("ushort", 2) if total < 1 << 16 else ("uint", 4)
            snap_t, self.snap_size = ("ushort", 2) if total * sm.spread < 1 << 16 else ("uint", 4)
            variant = smoothing_variant()
            self.lanes = swar_lanes(scene.nx, sum_size, bool(rt.device.endian_little), variant)
            fast: dict[str, object] = {} if self.lanes == 1 else dict(LANES=self.lanes)
            magic = quantise_multiplier(total, layout.max_value) if variant == "swar" else None
            if magic is not None:   # the atlas's quantisation as one 32-bit multiply (exact: checked for every sum)
                fast.update(QUANT_MUL=f"{magic[0]}u", QUANT_ADD=f"{magic[1]}u", QUANT_SHIFT=magic[2])
            window = dict(
                atlas_defines, RADIUS=sm.radius, FRAMES=sm.frames, RING=sm.history, SPREAD=sm.spread,
                SUM_T=sum_t, SNAP_T=snap_t, TOTAL_WEIGHT=f"{total}UL",
                QUANT_T="uint" if total * layout.max_value + total // 2 < 1 << 32 else "ulong",
                WS_INIT="{" + ",".join(map(str, sm.spatial_weights())) + "}",
                WT_INIT="{" + ",".join(map(str, sm.temporal_weights())) + "}",
            )
            # the per-cell kernels are the fallback of the swar ones, should a compiler crash on those
            variants = [("swar", {**window, **fast}), ("cell", window)] if fast else [("cell", window)]
            chosen, self.kernels = self._build(variants)
            if chosen == "cell":
                self.lanes = 1
            self.ring_len, self.spread = sm.history, sm.spread
            self.ring = rt.buffer(self.plane_bytes * self.ring_len)
            if self.spread > 1:
                self.snapshots = [rt.buffer(self.snap_size * self.cells) for _ in range(3)]   # older, newer, in progress
            self.sum_size = sum_size
            self.sums = (rt.buffer(self.cells * sum_size), rt.buffer(self.cells * sum_size))
            self.log.stage("smoothing")
        else:
            self.kernels = self._build([("bits", atlas_defines)])[1]
        self.log.stage("atlas")
        self.log.stage("density")

    def _build(self, variants: list) -> tuple[str, dict[str, cl.Kernel]]:
        """smoothing.cl in the first of ``variants`` whose build survives, launched first over the grid."""
        nz, ny, nx = self.shape
        cells = (nx, ny, nz)
        if self.window is None:
            names = ["atlas_from_bits", "density_from_bits"]
        else:
            names = ["smooth_x", "smooth_y", *(("smooth_z_sums", "blend_atlas", "blend_density") if self.window.spread > 1
                                               else ("smooth_z_atlas", "smooth_z_density"))]
        launches = {name: cells for name in names}
        if self.window is not None:
            launches["smooth_t"] = cells    # the swar variant launches smooth_t_swar instead, the cell variant smooth_t
            if self.lanes > 1:
                launches["smooth_t_swar"] = (nx // self.lanes, ny, nz)
        atlas_bytes = int(np.prod(self.layout.shape)) * self.layout.dtype.itemsize
        ring_len = 1 if self.window is None else self.window.history
        probe_bytes = max(self.plane_bytes * ring_len, 4 * self.cells, atlas_bytes) + 4096
        return self.rt.build("smoothing.cl", variants, launches, probe_bytes)

    def restart(self, cld: cl.Buffer, tick: int) -> None:
        """The history (and spread snapshots) start over as ``cld``, the plane of ``tick``."""
        if self.enabled:
            for slot in range(self.ring_len):
                cl.enqueue_copy(self.queue, self._ring(), cld, dst_offset=slot * self.plane_bytes, byte_count=self.plane_bytes)
            if self.spread > 1:
                # both finished snapshots start as the current density
                nz = self.shape[0]
                snapshots = self._snapshots()
                self._smooth_slab(0, nz, tick, into=snapshots[1], z_range=(0, nz))
                cl.enqueue_copy(self.queue, snapshots[0], snapshots[1])
                self.published_tick, self.job = tick, None
        self.invalidate()

    def invalidate(self) -> None:
        """Forget this tick's passes and atlas: the next request recomputes them."""
        self._atlas_tick = self._smoothed_tick = None

    # -- checkpoints ------------------------------------------------------------
    def buffers(self) -> dict[str, cl.Buffer]:
        if not self.enabled:
            return {}
        bufs = {"ring": self._ring()}
        if self.spread > 1:
            snapshots, sums = self._snapshots(), self._sums()
            bufs.update(snap_older=snapshots[0], snap_newer=snapshots[1], snap_fresh=snapshots[2],
                        sums_a=sums[0], sums_b=sums[1])
        return bufs

    def meta(self, tick: int) -> tuple[int, int, int]:
        """(published tick, job start, layers done), -1 for no job: the host side of a snapshot."""
        published = self.published_tick if self.spread > 1 else tick
        return published, (-1 if self.job is None else self.job.start), (-1 if self.job is None else self.job.z_done)

    def resume(self, published: int, job_start: int, z_done: int) -> None:
        """Inverse of :meth:`meta`, after the buffers were loaded."""
        self.published_tick = published
        self.job = None if job_start < 0 else SpreadJob(job_start, z_done)
        self.invalidate()

    # -- per tick ---------------------------------------------------------------
    def push(self, cld: cl.Buffer, tick: int) -> None:
        """Keep ``cld``, the plane of the tick just reached, and do this tick's share of a spread job."""
        if not self.enabled:
            return
        slot = tick % self.ring_len
        self.log.copy("smoothing", self._ring(), cld, dst_offset=slot * self.plane_bytes, byte_count=self.plane_bytes)
        if self.spread > 1:
            self._advance_spread(tick)

    def _smooth_slab(self, k0: int, k1: int, snapshot_tick: int, into=None, z_range=None) -> None:
        """t, x and y passes over layers [k0, k1) of the snapshot at ``snapshot_tick`` into
        ``sums[0]``; then, if ``z_range`` is given, the z pass over it into ``into``."""
        _, ny, nx = self.shape
        launch, stage, k = self.log.launch, "smoothing", self.kernels
        a, b = self._sums()
        if k1 > k0:
            # the swar kernels: one work-item per word of `lanes` sums along x
            slab, offset = (nx, ny, k1 - k0), (0, 0, k0)
            newest = np.uint32(snapshot_tick % self.ring_len)
            if self.lanes > 1:    # one work-item per word of `lanes` sums along x
                launch(stage, k["smooth_t_swar"], (nx // self.lanes, ny, k1 - k0), self._ring(), a, newest, offset=offset)
            else:
                launch(stage, k["smooth_t"], slab, self._ring(), a, newest, offset=offset)
            launch(stage, k["smooth_x"], slab, a, b, offset=offset)
            launch(stage, k["smooth_y"], slab, b, a, offset=offset)
        if z_range is not None and z_range[1] > z_range[0]:
            launch(stage, k["smooth_z_sums"], (nx, ny, z_range[1] - z_range[0]), a, into, offset=(0, 0, z_range[0]))

    def _advance_spread(self, tick: int) -> None:
        """One tick's share of a spread smoothing job.

        A job starts at every tick t that is a multiple of ``spread`` and smooths
        the snapshot of tick t in ``spread`` slabs of layers, one per tick; the
        z pass of a layer runs once the y pass has reached ``radius`` layers
        above it.  On the job's last tick the result becomes the newer snapshot.
        """
        assert self.window is not None, "only a spread window has jobs"
        n, nz, r = self.spread, self.shape[0], self.window.radius
        if tick % n == 0:
            self.job = SpreadJob(start=tick)
        if self.job is None:
            return
        job = self.job
        m = tick - job.start
        k0, k1 = m * nz // n, (m + 1) * nz // n
        z_end = nz if m == n - 1 else max(job.z_done, min(nz, k1 - r))
        self._smooth_slab(k0, k1, job.start, into=self._snapshots()[2], z_range=(job.z_done, z_end))
        job.z_done = z_end
        if m == n - 1:
            older, newer, fresh = self._snapshots()
            self.snapshots = [newer, fresh, older]
            self.published_tick, self.job = tick, None

    def _blend_phase(self, tick: int) -> np.uint32:
        return np.uint32(min(tick - self.published_tick, self.spread - 1))

    def _smooth(self, tick: int) -> None:
        """Temporal, x and y passes of ``tick`` into ``sums[0]``, once per tick."""
        if self._smoothed_tick == tick:
            return
        self._smoothed_tick = tick
        self._smooth_slab(0, self.shape[0], tick)

    # -- atlas and density, on demand --------------------------------------------
    def enqueue_atlas(self, cld: cl.Buffer, tick: int) -> cl.Buffer:
        """Make the device atlas current for ``tick`` (enqueued) and return its buffer."""
        if self._atlas_tick != tick:
            cells, k = self.shape[::-1], self.kernels
            if self.enabled and self.spread > 1:
                self.log.launch("atlas", k["blend_atlas"], cells, *self._snapshots()[:2], self.atlas_buf, self._blend_phase(tick))
            elif self.enabled:
                self._smooth(tick)
                self.log.launch("atlas", k["smooth_z_atlas"], cells, self._sums()[0], self.atlas_buf)
            else:
                self.log.launch("atlas", k["atlas_from_bits"], cells, cld, self.atlas_buf)
            self._atlas_tick = tick
        return self.atlas_buf

    def enqueue_density(self, cld: cl.Buffer, tick: int) -> cl.Buffer:
        """Compute the float32 density of ``tick`` (enqueued) and return its buffer."""
        if self.density_buf is None:
            self.density_buf = self.rt.buffer(4 * self.cells)
        cells, k = self.shape[::-1], self.kernels
        if self.enabled and self.spread > 1:
            self.log.launch("density", k["blend_density"], cells, *self._snapshots()[:2], self.density_buf,
                            self._blend_phase(tick), np.float32(1.0 / (self.total_weight * self.spread)))
        elif self.enabled:
            self._smooth(tick)
            self.log.launch("density", k["smooth_z_density"], cells, self._sums()[0], self.density_buf,
                            np.float32(1.0 / self.total_weight))
        else:
            self.log.launch("density", k["density_from_bits"], cells, cld, self.density_buf)
        return self.density_buf
