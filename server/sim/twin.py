"""NumPy twin of the server's automaton, in the same vocabulary as ``kernels/cl/automaton.cl``.

Plain bool arrays of shape (nz, ny, nx) instead of packed bit-planes: this is
the readable statement of the rules the kernels must match bit for bit.
Axis names follow Dobashi et al. 2000: i along x, j along y, k up.

The smoothing's twin (``kernels/cl/smoothing.cl``) is :mod:`flatcloud.proto.smoothing`,
which viewers share; :class:`ReferenceSimulation` runs both, the whole tick.
"""

from __future__ import annotations

import numpy as np

from flatcloud.proto.smoothing import SmoothingHistory, shifted
from flatcloud.server.sim.rng import Purpose, cell_random, tick_keys
from flatcloud.server.sim.scene import THRESHOLD_BITS, Effect, Scene
from flatcloud.server.sim.state import CloudState
from flatcloud.server.sim.supply import supply_tables, word_keys

_DRAW_SHIFT = np.uint32(32 - THRESHOLD_BITS)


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


def profile_thresholds(words: np.ndarray, profiles: np.ndarray, nx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(per word, per cell first-hit, per cell) thresholds that profiles encode: :func:`supply_tables` and thr back."""
    nz, ny, nxw, _ = words.shape
    q, slot = words[..., 0], words[..., 1]
    row = np.where((q > 0)[..., None], profiles[slot], 0).astype(np.uint32)          # (nz, ny, nxw, 64)
    first = row[..., :32].reshape(nz, ny, nxw * 32)[:, :, :nx]
    cell = row[..., 32:].reshape(nz, ny, nxw * 32)[:, :, :nx]
    return q, np.ascontiguousarray(first), np.ascontiguousarray(cell)


def supply_variable(v: np.ndarray, thr: np.ndarray, seed: int, tick: int, purpose: Purpose, tables=None) -> np.ndarray:
    """v' = v ∨ hit, each cell hit with its probability, skip-sampled a word at a time (:func:`supply_tables`)."""
    word_thr, first_thr = tables if tables is not None else supply_tables(thr)
    nz, ny, nx = v.shape
    keys = tick_keys(seed, tick, purpose)
    fired = (cell_random(word_keys(keys), cell_indices(word_thr.shape)) >> _DRAW_SHIFT) < word_thr
    k, j, w = np.nonzero(fired)
    hits = np.zeros_like(v)
    need = np.ones(len(w), bool)                       # no hit yet in the word
    for b in range(32):
        i = 32 * w + b
        inside = i < nx
        kk, jj, ii = k[inside], j[inside], i[inside]
        d = cell_random(keys, (ii + nx * (jj + ny * kk)).astype(np.uint32)) >> _DRAW_SHIFT
        n = need[inside]
        hit = np.where(n, d < first_thr[kk, jj, ii], d < thr[kk, jj, ii])
        hits[kk, jj, ii] = hit
        need[np.flatnonzero(inside)[hit]] = False
    return v | hits


def supply(hum, act, thr_hum, thr_act, seed: int, tick: int, tables=(None, None)):
    """hum' = hum ∨ (hit with p_hum), act' = act ∨ (hit with p_act), independent per cell and stream.

    Skip-sampled per word (:func:`supply_tables`); ``tables`` caches the tables of (hum, act)."""
    return (supply_variable(hum, thr_hum, seed, tick, Purpose.SUPPLY_HUM, tables[0]),
            supply_variable(act, thr_act, seed, tick, Purpose.SUPPLY_ACT, tables[1]))


def wind(field: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Shift each layer k along +x by ``shifts[k]`` cells; cells entering from outside are 0."""
    out = np.empty_like(field)
    for k, s in enumerate(shifts):
        out[k] = shifted(field[k], 1, int(s))
    return out


class ReferenceSimulation:
    """The whole tick in NumPy: growth, extinction and supply, wind, then smoothing and the atlas.

    Mirrors :class:`flatcloud.server.sim.pipeline.Pipeline`: ``step`` advances the
    automaton and pushes each cld plane into :attr:`smoothing`, a
    :class:`flatcloud.proto.smoothing.SmoothingHistory` (the code a viewer runs);
    ``atlas``/``density`` smooth the current history on demand.
    """

    def __init__(self, scene: Scene, state: CloudState | None = None) -> None:
        self.scene = scene
        self.thr_ext, self.thr_hum, self.thr_act = scene.thresholds()
        self._supply_tables = (supply_tables(self.thr_hum), supply_tables(self.thr_act))
        self._state = (state or CloudState.empty(scene.shape)).copy()
        self.smoothing = self._smoothing_history()

    def _smoothing_history(self) -> SmoothingHistory:
        """The smoothing restarted as the current cld (None: the scene does not smooth)."""
        sm = self.scene.smoothing if self.scene.wants(Effect.SMOOTHING) else None
        return SmoothingHistory(sm, self._state.cld, self._state.tick)

    def reset(self, state: CloudState | None = None) -> None:
        self._state = (state or CloudState.empty(self.scene.shape)).copy()
        self.smoothing = self._smoothing_history()

    def set_scene(self, scene: Scene) -> None:
        """Twin of :meth:`Pipeline.set_scene`: same grid and depth, state kept, smoothing restarted if it changed."""
        if scene.size != self.scene.size or scene.atlas_bits != self.scene.atlas_bits:
            raise ValueError("a running simulation keeps its grid and atlas depth")
        smoothing_changed = (scene.wants(Effect.SMOOTHING), scene.smoothing) != (self.scene.wants(Effect.SMOOTHING), self.scene.smoothing)
        self.scene = scene
        self.thr_ext, self.thr_hum, self.thr_act = scene.thresholds()
        self._supply_tables = (supply_tables(self.thr_hum), supply_tables(self.thr_act))
        if smoothing_changed:
            self.smoothing = self._smoothing_history()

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
                hum, act = supply(hum, act, self.thr_hum, self.thr_act, sc.seed, t, self._supply_tables)
            if sc.wants(Effect.WIND):
                shifts = sc.wind_shifts(t)
                hum, act, cld = wind(hum, shifts), wind(act, shifts), wind(cld, shifts)
            self._state = st = CloudState(hum, act, cld, t + 1)
            self.smoothing.push(cld, t + 1)

    def atlas(self) -> np.ndarray:
        return self.smoothing.atlas(self.scene.layout)

    def density(self) -> np.ndarray:
        return self.smoothing.density()
