"""The cloud automaton on the device: growth, extinction, supply and wind (``kernels/cl/automaton.cl``).

Theory of operation
-------------------
The state is three bit-planes, ``hum``, ``act`` and ``cld``, packed 32 cells to
a uint32 word along x.  One tick runs Dobashi et al. 2000's transition in
order: growth, then extinction, then supply, then wind.  Each effect the scene
asks for builds its kernel and thresholds once (:meth:`Automaton.build`); an
effect that is off, or can do nothing (supply with every probability 0, wind
with every speed 0), builds nothing and enqueues nothing.  Growth and wind are
double-buffered (``planes`` at t, ``spare`` for t + 1); extinction and supply
work in place.

By default (``FLATCLOUD_AUTOMATON=fused``) the effects a tick does run as one
kernel, ``fused``, a work-item per row: each plane is read once and written
once (into ``spare``); ``words`` runs it a work-item per word without wind,
then the wind kernel; ``separate`` enqueues a kernel per effect as described
above.  All three make the same draws with the same outcome.

Supply reads its thresholds (``FLATCLOUD_SUPPLY``) as per-word profiles by
default (``profiles``: a (q, profile) pair per word, background words sharing
one row of 64 thresholds, :func:`~flatcloud.server.sim.supply.supply_profiles`),
or from the full-grid per-cell tables (``cells``, kept to measure against):
again the same draws and outcome.

Growth stops paying once the automaton reaches its fixed point: with no act
bit left and no act supply possible, growth is the identity (hum' = hum,
cld' = cld, act' = 0), so the kernel flags whether any act' bit was produced
and the host drops growth from later ticks until the state is loaded again.

Supply and extinction make their draws in one of two forms
(``FLATCLOUD_DRAWS``): a word's 32 draws as ``uint16`` vectors (the default,
faster) or a cell at a time (``SCALAR_DRAWS``).  Every program is built and
launched first in a child process (:meth:`flatcloud.server.sim.opencl.Runtime.build`);
where the vector build crashes its compiler, the scalar form is used and the
fallback logged.  Same draws, same outcome.

NumPy twin: :mod:`flatcloud.server.sim.twin` (``growth``, ``extinction``,
``supply``, ``wind``), tested bit for bit in tests/server/sim/test_kernels.py.
"""

from __future__ import annotations

import os

import numpy as np
import pyopencl as cl

from flatcloud.proto import bitplanes
from flatcloud.server.sim.launches import LaunchLog
from flatcloud.server.sim.opencl import Runtime, kernel_variant
from flatcloud.server.sim.rng import Purpose, tick_keys
from flatcloud.server.sim.scene import Effect, Scene
from flatcloud.server.sim.supply import supply_profiles, supply_tables, word_keys
from flatcloud.server.sim.state import CloudState


#: How a tick runs the automaton, the first the default; ``FLATCLOUD_AUTOMATON`` picks one.
#: "fused": one pass over the rows does growth, extinction, supply and wind;
#: "words": growth, extinction and supply in one pass of a work-item per word, then wind;
#: "separate": a kernel per effect, as before (kept to measure against).
AUTOMATON_VARIANTS = ("fused", "words", "separate")
AUTOMATON_VARIANT_ENV = "FLATCLOUD_AUTOMATON"


#: How supply reads its thresholds, the first the default; ``FLATCLOUD_SUPPLY`` picks one.
#: "profiles": a per-word (q, profile) pair and a table of the distinct word profiles
#: (background words share one), :func:`flatcloud.server.sim.supply.supply_profiles`;
#: "cells": full-grid per-cell tables of first-hit and cell thresholds (kept to measure against).
#: Both make the same draws with the same outcome.
SUPPLY_VARIANTS = ("profiles", "cells")
SUPPLY_VARIANT_ENV = "FLATCLOUD_SUPPLY"


#: How the supply and extinction draws are computed, ``FLATCLOUD_DRAWS`` picks one: "vector" (a word's 32 draws
#: as two uint16 vectors) or "scalar" (a cell at a time, loops not vectorised: the fallback where a compiler
#: crashes on the vectors, as LLVM 14's x86 back end was reported to on AVX-512).
#: Unset, the vector form is used where the device's compiler survives it and the scalar form elsewhere.
DRAWS_VARIANTS = ("vector", "scalar")
DRAWS_VARIANT_ENV = "FLATCLOUD_DRAWS"
DRAWS_DEFINES: dict[str, dict[str, object]] = {"vector": {}, "scalar": {"SCALAR_DRAWS": 1}}


def draws_variants() -> tuple[str, ...]:
    """The draws forms to try in order: ``FLATCLOUD_DRAWS``'s alone, or (unset) vector then scalar."""
    if not os.environ.get(DRAWS_VARIANT_ENV, "").strip():
        return DRAWS_VARIANTS
    return (kernel_variant(DRAWS_VARIANT_ENV, DRAWS_VARIANTS, "a draws"),)


def supply_variant() -> str:
    """The variant named by ``FLATCLOUD_SUPPLY`` (default: the first of :data:`SUPPLY_VARIANTS`)."""
    return kernel_variant(SUPPLY_VARIANT_ENV, SUPPLY_VARIANTS, "a supply")


def automaton_variant() -> str:
    """The variant named by ``FLATCLOUD_AUTOMATON`` (default: the first of :data:`AUTOMATON_VARIANTS`)."""
    return kernel_variant(AUTOMATON_VARIANT_ENV, AUTOMATON_VARIANTS, "an automaton")


def _nonzero_box(thr: np.ndarray):
    """Launch ranges covering every cell with a non-zero threshold, or None.

    Returns ((offset, size) in cells, (offset, size) in words), both as (x, y, z);
    the x range is widened to whole words (supply works a word at a time).
    """
    nz_idx = [np.flatnonzero(thr.any(axis=tuple(a for a in range(3) if a != axis))) for axis in range(3)]
    if any(len(ix) == 0 for ix in nz_idx):
        return None
    (k0, k1), (j0, j1), (i0, i1) = ((ix[0], ix[-1] + 1) for ix in nz_idx)
    w0, w1 = i0 // 32, -(-i1 // 32)
    i0, i1 = 32 * w0, min(thr.shape[2], 32 * w1)
    return ((i0, j0, k0), (i1 - i0, j1 - j0, k1 - k0)), ((w0, j0, k0), (w1 - w0, j1 - j0, k1 - k0))


def _word_max(thr: np.ndarray) -> np.ndarray:
    """The largest threshold of each bit-plane word's cells, (nz, ny, nxw) uint32."""
    nz, ny, nx = thr.shape
    nxw = bitplanes.words_per_row(nx)
    padded = np.zeros((nz, ny, nxw * 32), np.uint32)
    padded[:, :, :nx] = thr
    return padded.reshape(nz, ny, nxw, 32).max(axis=-1)


class Automaton:
    """The bit-planes of one grid and the automaton kernels its scene asks for."""

    def __init__(self, scene: Scene, runtime: Runtime, log: LaunchLog) -> None:
        self.rt, self.log, self.queue = runtime, log, runtime.queue
        nxw = bitplanes.words_per_row(scene.nx)
        self.nx = scene.nx
        #: the grid's defines, shared by every program on these planes
        self.grid = dict(NX=scene.nx, NY=scene.ny, NZ=scene.nz, NXW=nxw, LAST_MASK=f"{bitplanes.last_word_mask(scene.nx):#x}u")
        self.word_shape = (scene.nz, scene.ny, nxw)
        self.plane_bytes = scene.nz * scene.ny * nxw * 4
        self.planes = [runtime.buffer(self.plane_bytes) for _ in range(3)]   # hum, act, cld at the current tick
        self.spare: list[cl.Buffer] | None = None                            # tick + 1 of growth and wind
        self.scene = scene
        self.growth: cl.Kernel | None = None
        self.extinction: cl.Kernel | None = None
        self.supply: cl.Kernel | None = None
        self.wind: cl.Kernel | None = None
        self.act_any: cl.Buffer | None = None          # growth: set to the tick's tag when act' has a bit
        self._act_any_host = np.zeros(1, np.int32)
        self._act_any_read: tuple[cl.Event, int] | None = None
        self.thr_ext: cl.Buffer | None = None
        self.fired_words: list[float] = []
        self.supplies: list = []   # (plane index, (word, first, cell) thresholds, purpose, cell range, word range) per supplied variable
        self.shifts: cl.Buffer | None = None
        self.growth_active = False
        self.variant = automaton_variant()
        self.draws_order = draws_variants()
        #: the draws form each automaton program was built with (program defines: "vector" or "scalar")
        self.draws: dict[str, str] = {}
        self.supply_variant = supply_variant()
        #: fused kernels, without and with wind (None: separate kernels, or nothing to fuse)
        self.fused: dict[bool, cl.Kernel | None] = {False: None, True: None}
        self.build(scene)

    @property
    def cld(self) -> cl.Buffer:
        """The cloud plane of the current tick (what the smoothing reads)."""
        return self.planes[2]

    def build(self, scene: Scene) -> None:
        """Kernels and per-cell thresholds of the automaton effects ``scene`` asks for (same grid)."""
        rt = self.rt
        self.scene = scene
        thr_ext, thr_hum, thr_act = scene.thresholds()
        self.growth = self.extinction = self.supply = self.wind = None
        self.act_any = self.thr_ext = self.shifts = None
        double = scene.wants(Effect.GROWTH) or scene.wind_moves() or (self.variant != "separate" and scene.wants(Effect.EXTINCTION))
        if double and self.spare is None:
            self.spare = [rt.buffer(self.plane_bytes) for _ in range(3)]
        automaton: dict[str, cl.Kernel] = {}
        profiles = self.supply_variant == "profiles"
        separate = [name for name, on in (
            ("growth", scene.wants(Effect.GROWTH)),
            ("extinction", scene.wants(Effect.EXTINCTION) and thr_ext.any()),
            ("supply_profiles" if profiles else "supply", scene.wants(Effect.SUPPLY) and (thr_hum.any() or thr_act.any())),
            ("wind", scene.wind_moves())) if on]
        if separate:
            automaton = self._kernels(self.grid, separate)
        if scene.wants(Effect.GROWTH):
            self.growth = automaton["growth"]
            self.act_any = rt.upload(np.zeros(1, np.int32))
        if scene.wants(Effect.EXTINCTION) and thr_ext.any():
            self.extinction = automaton["extinction"]
            self.thr_ext = rt.upload(thr_ext)
        self.supplies = []
        self.supply_max: dict[int, cl.Buffer] = {}   # per supplied plane: each word's largest cell threshold (fused path, "cells")
        self.fired_words = []      # per supplied variable: words expected to draw their cells each tick
        #: per supplied variable: the threshold bytes its supply reads a tick, expected (the bench's traffic model)
        self.supply_traffic: list[int] = []
        if scene.wants(Effect.SUPPLY):
            for plane, thr, purpose in ((0, thr_hum, Purpose.SUPPLY_HUM), (1, thr_act, Purpose.SUPPLY_ACT)):
                box = _nonzero_box(thr)
                if box is not None:
                    word_thr, first_thr = supply_tables(thr)
                    box_words = int(np.prod(box[1][1]))
                    fired = float(word_thr.sum(dtype=np.float64)) / (1 << 24)
                    if profiles:   # (words, profiles): the supply_profiles kernel's order
                        words, table = supply_profiles(thr, (word_thr, first_thr))
                        self.supplies.append((plane, tuple(rt.upload(t) for t in (words, table)), purpose, *box))
                        # (q, profile) of each word; a row of 64 thresholds per fired word of its own profile, shared rows once
                        slot = words[..., 1]
                        shared = np.bincount(slot.ravel(), minlength=len(table)) > 1
                        own_fired = float(word_thr[~shared[slot]].sum(dtype=np.float64)) / (1 << 24)
                        self.supply_traffic.append(int(8 * box_words + 256 * (own_fired + shared.sum())))
                    else:          # (word, first, cell): the supply kernel's order
                        self.supplies.append((plane, tuple(rt.upload(t) for t in (word_thr, first_thr, thr)), purpose, *box))
                        self.supply_max[plane] = rt.upload(_word_max(thr))
                        self.supply_traffic.append(int(4 * box_words + 8 * 32 * fired))   # q of each word; two per cell of a fired word
                    self.fired_words.append(fired)
            if self.supplies:
                self.supply = automaton["supply_profiles" if profiles else "supply"]
        if scene.wind_moves():
            self.wind = automaton["wind"]
            self.shifts = rt.buffer(4 * scene.nz)
        self.fused = {False: None, True: None}
        if self.variant == "words" and (self.growth is not None or self.extinction is not None):
            flags = {f"FUSE_{name}": 1 for name, on in (("GROWTH", self.growth), ("EXTINCTION", self.extinction)) if on is not None}
            flags.update({("FUSE_SUPPLY_HUM", "FUSE_SUPPLY_ACT")[plane]: 1 for plane, *_ in self.supplies})
            if self.supplies and profiles:
                flags["SUPPLY_PROFILES"] = 1
            self.fused[False] = self._kernels({**self.grid, "FUSED": 1, "FUSED_WORD": 1, **flags}, ["fused"])["fused"]
            self.log.stage("automaton")
        if self.variant == "fused" and (self.growth is not None or self.extinction is not None or self.wind is not None):
            flags = {f"FUSE_{name}": 1 for name, on in (("GROWTH", self.growth), ("EXTINCTION", self.extinction), ("WIND", self.wind)) if on is not None}
            flags.update({("FUSE_SUPPLY_HUM", "FUSE_SUPPLY_ACT")[plane]: 1 for plane, *_ in self.supplies})
            if self.supplies and profiles:
                flags["SUPPLY_PROFILES"] = 1
            for moves in (False, True) if self.wind is not None else (False,):
                defines = {**self.grid, "FUSED": 1, **flags}
                if not moves:
                    defines.pop("FUSE_WIND", None)
                self.fused[moves] = self._kernels(defines, ["fused"])["fused"]
            self.log.stage("automaton")
        for name, built in (("growth", self.growth), ("extinction", self.extinction), ("supply", self.supply), ("wind", self.wind)):
            if built is not None:
                self.log.stage(name)
        self.growth_active = self.growth is not None
        self._act_any_read = None

    def _kernels(self, defines: dict[str, object], names: list[str]) -> dict[str, cl.Kernel]:
        """The kernels of automaton.cl with ``defines``, in the first draws form whose build survives
        (:meth:`flatcloud.server.sim.opencl.Runtime.build`), the ones this scene launches (``names``)
        launched first as this grid launches them."""
        words = self.word_shape[::-1]
        rows = words if "FUSED_WORD" in defines else words[1:]
        launches = {name: rows if name == "fused" else words for name in names}
        nz, ny, nxw = self.word_shape
        probe_bytes = max(4 * 32 * nxw * ny * nz, 8 * nxw * ny * nz) + 4096   # the per-cell tables, the (q, profile) pairs
        variants = [(name, {**defines, **DRAWS_DEFINES[name]}) for name in self.draws_order]
        name, kernels = self.rt.build("automaton.cl", variants, launches, probe_bytes)
        self.draws[" ".join(f"{k}={v}" for k, v in sorted(defines.items()) if k not in self.grid) or "separate kernels"] = name
        return kernels

    # -- state ----------------------------------------------------------------
    def load(self, state: CloudState) -> None:
        """Upload ``state``'s planes (enqueued); growth runs again until it finds the fixed point."""
        for buf, field in zip(self.planes, (state.hum, state.act, state.cld)):
            cl.enqueue_copy(self.queue, buf, bitplanes.pack(field))
        self.resume(growth_active=True)

    def resume(self, growth_active: bool) -> None:
        """After loading planes: whether growth still runs (False once the fixed point was found)."""
        self.growth_active = growth_active and self.growth is not None
        self._act_any_read = None

    def buffers(self) -> dict[str, cl.Buffer]:
        return {"hum": self.planes[0], "act": self.planes[1], "cld": self.planes[2]}

    def state(self, tick: int) -> CloudState:
        """The planes as bool fields; the caller has synchronised the queue."""
        fields = []
        for buf in self.planes:
            words = np.empty(self.word_shape, np.uint32)
            cl.enqueue_copy(self.queue, words, buf)
            fields.append(bitplanes.unpack(words, self.nx))
        hum, act, cld = fields
        return CloudState(hum, act, cld, tick=tick)

    # -- the tick -------------------------------------------------------------
    def _spares(self) -> list[cl.Buffer]:
        """The planes of tick + 1 (build() makes them for every effect that writes them)."""
        assert self.spare is not None, "build() makes the spare planes of every effect that writes tick + 1"
        return self.spare

    def _swap(self) -> None:
        self.planes, self.spare = self._spares(), self.planes

    def _check_fixed_point(self) -> None:
        if self._act_any_read is None:
            return
        event, tag = self._act_any_read
        event.wait()
        self._act_any_read = None
        if self._act_any_host[0] != tag:
            self.growth_active = False   # no act anywhere and none can be supplied: growth is the identity

    def step(self, t: int) -> None:
        """Enqueue the transition from tick ``t`` to ``t + 1``: growth, extinction, supply, wind."""
        if self.fused[False] is not None:
            self._step_fused(t)
        else:
            self._step_separate(t)

    def _supply_args(self, t: int, plane: int) -> list:
        for p, thr, purpose, *_ in self.supplies:
            if p == plane:
                keys = tick_keys(self.scene.seed, t, purpose)
                draw_keys = list(map(np.uint32, (*keys, *word_keys(keys))))
                if self.supply_variant == "profiles":
                    return [*thr, *draw_keys]   # words, profiles
                word_thr, first_thr, cell_thr = thr
                return [word_thr, self.supply_max[plane], first_thr, cell_thr, *draw_keys]
        return []

    def _step_fused(self, t: int) -> None:
        """One launch for every effect this tick does; supply alone (growth at its fixed point, no
        extinction, no wind this tick) runs the separate supply kernel over its box, in place."""
        sc, log = self.scene, self.log
        self._check_fixed_point()
        grow = self.growth is not None and self.growth_active
        if self.growth is not None and not grow:
            log.stats["growth"].skipped += 1
        shifts = sc.wind_shifts(t) if self.wind is not None else None
        moves = shifts is not None and bool(shifts.any())
        if self.wind is not None and not moves:
            log.stats["wind"].skipped += 1
        by_word = self.variant == "words"
        if not (grow or self.extinction is not None or (moves and not by_word)):
            self._supply_separately(t)
        else:
            self._launch_fused(t, grow, moves and not by_word, shifts)
        if moves and by_word:
            assert shifts is not None, "moves: the wind's shifts of this tick"
            log.keep.append(shifts)
            log.copy("wind", self.shifts, shifts, is_blocking=False)
            log.launch("wind", self.wind, self.word_shape[::-1], *self.planes, *self._spares(), self.shifts)
            self._swap()

    def _launch_fused(self, t: int, grow: bool, moves: bool, shifts) -> None:
        sc, log = self.scene, self.log
        args: list = [*self.planes, *self._spares()]
        applied = []
        tag = t % ((1 << 31) - 1) + 1   # never 0, the flag's initial value
        if self.growth is not None:
            args += [self.act_any, np.int32(tag), np.int32(grow)]
            if grow:
                applied.append("growth")
        if self.extinction is not None:
            args += [self.thr_ext, *map(np.uint32, tick_keys(sc.seed, t, Purpose.EXTINCTION))]
            applied.append("extinction")
        for plane in (0, 1):
            args += self._supply_args(t, plane)
        if self.supplies:
            applied.append("supply")
        if moves:
            log.keep.append(shifts)
            log.copy("wind", self.shifts, shifts, is_blocking=False)
            args.append(self.shifts)
            applied.append("wind")
        size = self.word_shape[::-1] if self.variant == "words" else self.word_shape[1::-1]   # words, or rows
        log.launch("automaton", self.fused[moves], size, *args, also=applied)
        self._swap()
        if grow and not sc.act_supply_possible():
            assert self.act_any is not None, "build() makes act_any with the growth kernel"
            ev = cl.enqueue_copy(self.queue, self._act_any_host, self.act_any, is_blocking=False)
            self._act_any_read = (ev, tag)

    def _supply_separately(self, t: int) -> None:
        for plane, thr, purpose, (cell_offset, cell_size), (word_offset, word_size) in self.supplies:
            keys = tick_keys(self.scene.seed, t, purpose)
            self.log.launch("supply", self.supply, word_size, self.planes[plane], *thr,
                            *map(np.uint32, (*keys, *word_keys(keys))), offset=word_offset)

    def _step_separate(self, t: int) -> None:
        sc, launch = self.scene, self.log.launch
        words = self.word_shape[::-1]   # global size (nxw, ny, nz)
        self._check_fixed_point()
        if self.growth is not None:
            if self.growth_active:
                tag = t % ((1 << 31) - 1) + 1   # never 0, the flag's initial value
                launch("growth", self.growth, words, *self.planes, *self._spares(), self.act_any, np.int32(tag))
                self._swap()
                if not sc.act_supply_possible():
                    assert self.act_any is not None, "build() makes act_any with the growth kernel"
                    ev = cl.enqueue_copy(self.queue, self._act_any_host, self.act_any, is_blocking=False)
                    self._act_any_read = (ev, tag)
            else:
                self.log.stats["growth"].skipped += 1
        if self.extinction is not None:
            launch("extinction", self.extinction, words, self.planes[2], self.thr_ext,
                   *map(np.uint32, tick_keys(sc.seed, t, Purpose.EXTINCTION)))
        self._supply_separately(t)
        if self.wind is not None:
            shifts = sc.wind_shifts(t)
            if shifts.any():
                self.log.keep.append(shifts)
                self.log.copy("wind", self.shifts, shifts, is_blocking=False)
                launch("wind", self.wind, words, *self.planes, *self._spares(), self.shifts)
                self._swap()
            else:
                self.log.stats["wind"].skipped += 1
