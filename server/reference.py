"""NumPy twin of every device stage, in the same vocabulary as ``kernels/*.cl``.

Plain bool arrays of shape (nz, ny, nx) instead of packed bit-planes: this is
the readable statement of the rules the kernels must match bit for bit.
Axis names follow Dobashi et al. 2000: i along x, j along y, k up.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from flatcloud.proto.atlas import AtlasLayout
from flatcloud.server.rng import Purpose, cell_random, tick_keys
from flatcloud.server.scene import THRESHOLD_BITS, Effect, Scene, Smoothing
from flatcloud.server.state import CloudState

_DRAW_SHIFT = np.uint32(32 - THRESHOLD_BITS)


def shifted(a: np.ndarray, axis: int, offset: int) -> np.ndarray:
    """``out[..., x, ...] = a[..., x - offset, ...]``; cells entering from outside are 0."""
    out = np.zeros_like(a)
    n = a.shape[axis]
    if abs(offset) >= n:
        return out
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    if offset >= 0:
        src[axis], dst[axis] = slice(0, n - offset), slice(offset, n)
    else:
        src[axis], dst[axis] = slice(-offset, n), slice(0, n + offset)
    out[tuple(dst)] = a[tuple(src)]
    return out


# axis numbers of (nz, ny, nx) arrays
_X, _Y, _Z = 2, 1, 0


def f_act(act: np.ndarray) -> np.ndarray:
    """OR of act over the 11-cell neighbourhood: i±1, j±1, k±1, i±2, j±2 and k−2 (not k+2: clouds grow up)."""
    f = np.zeros_like(act)
    for axis, offsets in ((_X, (1, -1, 2, -2)), (_Y, (1, -1, 2, -2)), (_Z, (1, -1, 2))):
        for o in offsets:
            # neighbour at index - o  is  value shifted by +o
            f |= shifted(act, axis, o)
    return f


def growth(hum, act, cld):
    """Dobashi's growth rules, all read at time t: hum' = hum ∧ ¬act, cld' = cld ∨ act, act' = ¬act ∧ hum ∧ f_act."""
    return hum & ~act, ~act & hum & f_act(act), cld | act


def cell_indices(shape) -> np.ndarray:
    """Linear cell index i + nx·(j + ny·k), the counter every draw hashes."""
    return np.arange(int(np.prod(shape)), dtype=np.uint32).reshape(shape)


def draws(seed: int, tick: int, purpose: Purpose, shape) -> np.ndarray:
    """24-bit uniform draw per cell for one (seed, tick, purpose)."""
    return cell_random(tick_keys(seed, tick, purpose), cell_indices(shape)) >> _DRAW_SHIFT


def extinction(cld, thr_ext, seed: int, tick: int):
    """cld' = cld ∧ (rnd ≥ p_ext): a cloud cell dies with probability p_ext."""
    return cld & ~(draws(seed, tick, Purpose.EXTINCTION, cld.shape) < thr_ext)


def supply(hum, act, thr_hum, thr_act, seed: int, tick: int):
    """hum' = hum ∨ (rnd < p_hum), act' = act ∨ (rnd < p_act), independent draws per cell."""
    return (hum | (draws(seed, tick, Purpose.SUPPLY_HUM, hum.shape) < thr_hum),
            act | (draws(seed, tick, Purpose.SUPPLY_ACT, act.shape) < thr_act))


def wind(field: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Shift each layer k along +x by ``shifts[k]`` cells; cells entering from outside are 0."""
    out = np.empty_like(field)
    for k, s in enumerate(shifts):
        out[k] = shifted(field[k], 1, int(s))
    return out


def smoothing_sums(history, smoothing: Smoothing) -> np.ndarray:
    """Integer space-time weighted sum of cld; ``history`` is newest first, ``frames`` long.

    Separable: the temporal sum, then x, y and z passes, each with zero outside
    the grid.  Weights are integers so the device matches exactly.
    """
    wt, ws, r = smoothing.temporal_weights(), smoothing.spatial_weights(), smoothing.radius
    s = np.zeros(history[0].shape, dtype=np.uint32)
    for w, cld in zip(wt, history):
        s += np.uint32(w) * cld.astype(np.uint32)
    for axis in (_X, _Y, _Z):
        acc = np.zeros_like(s)
        for o in range(-r, r + 1):
            acc += np.uint32(ws[o + r]) * shifted(s, axis, -o)   # s at index + o
        s = acc
    return s


def quantise(sums: np.ndarray, total_weight: int, layout: AtlasLayout) -> np.ndarray:
    """Round-to-nearest ``sums / total * max`` in integers: (sums·max + total/2) // total."""
    q = (sums.astype(np.uint64) * np.uint64(layout.max_value) + np.uint64(total_weight // 2)) // np.uint64(total_weight)
    return q.astype(layout.dtype)


def density_from_sums(sums: np.ndarray, total_weight: int) -> np.ndarray:
    """Continuous density in [0, 1] as float32: float(sums) · float32(1/total)."""
    return sums.astype(np.float32) * np.float32(1.0 / total_weight)


class ReferenceSimulation:
    """The whole tick in NumPy: growth, extinction and supply, wind, then smoothing and the atlas.

    Mirrors :class:`flatcloud.server.pipeline.Pipeline`: ``step`` advances the
    automaton, ``atlas``/``density`` smooth the current history on demand.
    """

    def __init__(self, scene: Scene, state: CloudState | None = None) -> None:
        self.scene = scene
        self.thr_ext, self.thr_hum, self.thr_act = scene.thresholds()
        self.reset(state)

    def reset(self, state: CloudState | None = None) -> None:
        self._state = (state or CloudState.empty(self.scene.shape)).copy()
        self._reset_tick = self._state.tick
        sm = self.scene.smoothing
        keep = sm.history if self.scene.wants(Effect.SMOOTHING) else 1
        self.history = deque([self._state.cld.copy()] * keep, maxlen=keep)
        if self.scene.wants(Effect.SMOOTHING) and sm.spread > 1:
            first = smoothing_sums(list(self.history)[: sm.frames], sm)
            self.snapshots = [first, first]          # older, newer
            self.published_tick = self._state.tick

    def set_scene(self, scene: Scene) -> None:
        """Twin of :meth:`Pipeline.set_scene`: same grid and depth, state kept, smoothing restarted if it changed."""
        if scene.size != self.scene.size or scene.atlas_bits != self.scene.atlas_bits:
            raise ValueError("a running simulation keeps its grid and atlas depth")
        smoothing_changed = (scene.wants(Effect.SMOOTHING), scene.smoothing) != (self.scene.wants(Effect.SMOOTHING), self.scene.smoothing)
        self.scene = scene
        self.thr_ext, self.thr_hum, self.thr_act = scene.thresholds()
        if smoothing_changed:
            state, tick = self._state, self._state.tick
            self.reset(state)
            self._reset_tick = tick

    @property
    def tick(self) -> int:
        return self._state.tick

    def state(self) -> CloudState:
        return self._state.copy()

    def sync(self) -> None:
        """Nothing to wait for: NumPy is synchronous (here for symmetry with the device pipeline)."""

    def step(self, ticks: int = 1) -> None:
        sc, st = self.scene, self._state
        for _ in range(ticks):
            t = st.tick
            hum, act, cld = st.hum, st.act, st.cld
            if sc.wants(Effect.GROWTH):
                hum, act, cld = growth(hum, act, cld)
            if sc.wants(Effect.EXTINCTION):
                cld = extinction(cld, self.thr_ext, sc.seed, t)
            if sc.wants(Effect.SUPPLY):
                hum, act = supply(hum, act, self.thr_hum, self.thr_act, sc.seed, t)
            if sc.wants(Effect.WIND):
                shifts = sc.wind_shifts(t)
                hum, act, cld = wind(hum, shifts), wind(act, shifts), wind(cld, shifts)
            self._state = st = CloudState(hum, act, cld, t + 1)
            self.history.appendleft(cld)
            self._publish_spread_snapshot()

    def _publish_spread_snapshot(self) -> None:
        """Spread smoothing: the snapshot of tick s (a multiple of spread, after the start)
        is finished ``spread - 1`` ticks later; the whole-volume sums equal the slab-wise ones."""
        sm, t = self.scene.smoothing, self._state.tick
        if not self.scene.wants(Effect.SMOOTHING) or sm.spread == 1:
            return
        start = t - (sm.spread - 1)
        if start > self._reset_tick and start % sm.spread == 0:
            history = list(self.history)[sm.spread - 1: sm.spread - 1 + sm.frames]
            self.snapshots = [self.snapshots[1], smoothing_sums(history, sm)]
            self.published_tick = t

    def _sums(self) -> tuple[np.ndarray, int]:
        sm = self.scene.smoothing
        if self.scene.wants(Effect.SMOOTHING) and sm.spread > 1:
            # m + 1 parts of spread toward the newer snapshot
            m = min(self._state.tick - self.published_tick, sm.spread - 1)
            older, newer = self.snapshots
            blended = older * np.uint32(sm.spread - 1 - m) + newer * np.uint32(m + 1)
            return blended, sm.total_weight() * sm.spread
        if self.scene.wants(Effect.SMOOTHING):
            return smoothing_sums(list(self.history)[: sm.frames], sm), sm.total_weight()
        return self._state.cld.astype(np.uint32), 1

    def atlas(self) -> np.ndarray:
        sums, total = self._sums()
        return self.scene.layout.pack(quantise(sums, total, self.scene.layout))

    def density(self) -> np.ndarray:
        return density_from_sums(*self._sums())
