"""The integer smoothing: cld bit-planes to the density and the atlas, bit for bit.

Part of the contract: the server's ``kernels/cl/smoothing.cl`` must match this
exactly (tests/server/sim/test_kernels.py), and a viewer that rebuilds the atlas from
cloud cells runs this very code, so both sides agree on every texel.

Theory of operation
-------------------
The density is a space-time weighted average of the cloud bit-plane ``cld``
(Dobashi et al. 2000 smooth the automaton's binary field the same way): the
last ``frames`` planes weighted in time, then a (2·radius + 1)-tap window along
x, y and z, all with integer weights (box: ones; gaussian: binomial
coefficients, the integer Gaussian), zero outside the grid.  The integer sums
are quantised into the atlas as ``(sums · max + total/2) // total``, and the
float density is ``float(sums) · float32(1/total)``.

With ``spread = N > 1`` the sums of the automaton snapshot of each tick s that
is a multiple of N are finished at tick s + N − 1, and the atlas blends the last
two finished snapshots as ``older · (N − 1 − m) + newer · (m + 1)`` out of
``total · N``, with m ticks since the newer one finished.

:class:`SmoothingHistory` holds what the next atlas depends on: the ring of the
last ``history`` cld planes and, when spread, the two finished snapshots.

Pure NumPy, no I/O: both ``flatcloud.server`` and ``flatcloud.client`` import it.
"""

from __future__ import annotations

import enum
import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from flatcloud.proto import bitplanes
from flatcloud.proto.atlas import AtlasLayout


class SmoothingKernel(str, enum.Enum):
    BOX = "box"
    GAUSSIAN = "gaussian"      # binomial weights: the integer Gaussian, sigma = sqrt(n)/2 for n+1 taps


@dataclass(frozen=True)
class Smoothing:
    """Space-time window of the density.

    ``spread`` > 1 spreads the smoothing of one automaton snapshot over that
    many ticks (a slab of layers per tick, as the seed paper does) and
    interpolates the atlas between the last two finished snapshots: each tick
    pays 1/spread of the smoothing, and the density lags the automaton by
    spread - 1 to 2·spread - 2 ticks more.
    """

    radius: int = 1
    frames: int = 2
    kernel: SmoothingKernel = SmoothingKernel.BOX
    spread: int = 1

    @property
    def history(self) -> int:
        """Ticks of cld the smoothing must keep: the window, plus the ticks a spread job lasts."""
        return self.frames + self.spread - 1

    def spatial_weights(self) -> np.ndarray:
        return _weights(self.kernel, 2 * self.radius + 1)

    def temporal_weights(self) -> np.ndarray:
        """Weights of the last ``frames`` ticks, newest first."""
        return _weights(self.kernel, self.frames)

    def total_weight(self) -> int:
        return int(self.temporal_weights().sum()) * int(self.spatial_weights().sum()) ** 3


def _weights(kernel: SmoothingKernel, taps: int) -> np.ndarray:
    if kernel is SmoothingKernel.BOX:
        return np.ones(taps, dtype=np.uint32)
    return np.array([math.comb(taps - 1, t) for t in range(taps)], dtype=np.uint32)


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


def sums_dtype(total_weight: int) -> np.dtype:
    """The narrowest unsigned integer that holds every partial sum of a window of ``total_weight``."""
    for dtype in (np.uint8, np.uint16, np.uint32):
        if total_weight <= np.iinfo(dtype).max:
            return np.dtype(dtype)
    raise ValueError(f"a smoothing window's total weight must be below 2**32, got {total_weight}")


def _axis_pass(s: np.ndarray, axis: int, weights: np.ndarray) -> np.ndarray:
    """``out[i] = Σ_o weights[o + r] · s[i + o]`` along ``axis``, zero outside the grid (in place over slices)."""
    r = len(weights) // 2
    n = s.shape[axis]
    out = s * s.dtype.type(weights[r]) if weights[r] != 1 else s.copy()
    if axis == s.ndim - 1 and s.flags.c_contiguous:
        return _last_axis_pass(s, out, weights)
    for o in range(1, r + 1):
        if o >= n:
            break
        lo = [slice(None)] * s.ndim
        hi = [slice(None)] * s.ndim
        lo[axis], hi[axis] = slice(0, n - o), slice(o, n)
        lo_t, hi_t = tuple(lo), tuple(hi)
        w_plus, w_minus = s.dtype.type(weights[r + o]), s.dtype.type(weights[r - o])
        out[lo_t] += s[hi_t] if w_plus == 1 else s[hi_t] * w_plus      # s at index + o
        out[hi_t] += s[lo_t] if w_minus == 1 else s[lo_t] * w_minus    # s at index - o
    return out


def _last_axis_pass(s: np.ndarray, out: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """:func:`_axis_pass` along the contiguous last axis, as shifts of the flat array (NumPy runs
    those as one long loop, not one short loop per row) minus what crossed into the next row."""
    r, n = len(weights) // 2, s.shape[-1]
    flat, out_flat = s.reshape(-1), out.reshape(-1)
    rows, out_rows = s.reshape(-1, n), out.reshape(-1, n)
    for o in range(1, min(r, n - 1) + 1):
        w_plus, w_minus = s.dtype.type(weights[r + o]), s.dtype.type(weights[r - o])
        # + o: cell c gets s[c + o]; the last o cells of a row got the next row's first o (taken back out,
        # exactly: unsigned sums wrap and unwrap)
        out_flat[:-o] += flat[o:] if w_plus == 1 else flat[o:] * w_plus
        out_rows[:-1, n - o:] -= rows[1:, :o] if w_plus == 1 else rows[1:, :o] * w_plus
        out_flat[o:] += flat[:-o] if w_minus == 1 else flat[:-o] * w_minus
        out_rows[1:, :o] -= rows[:-1, n - o:] if w_minus == 1 else rows[:-1, n - o:] * w_minus
    return out


def smoothing_sums(history, smoothing: Smoothing, nx: int | None = None) -> np.ndarray:
    """Integer space-time weighted sum of cld; ``history`` is newest first, ``frames`` long.

    Separable: the temporal sum, then x, y and z passes, each with zero outside
    the grid (``smooth_t``, ``smooth_x``, ``smooth_y``, ``smooth_z_*`` in
    ``kernels/cl/smoothing.cl``).  Weights are integers so the device matches
    exactly; every partial sum is at most the window's total weight, so the
    passes run in the narrowest integer type that holds it (as the device's
    sums do) and the result is returned as uint32.  Planes are 0/1 fields
    ``(nz, ny, nx)``, or packed words (proto/bitplanes.py) when ``nx`` is given.
    """
    return narrow_sums(history, smoothing, nx).astype(np.uint32, copy=False)


#: Cells one slab of the smoothing works on at a time (plus its halo of ``radius`` layers each side): what
#: bounds the smoothing's scratch memory, whatever the grid (proto/README.md, "Viewer memory").
SLAB_CELLS = 1 << 21


def slabs(shape: tuple[int, int, int], radius: int) -> list[tuple[int, int]]:
    """The z ranges [z0, z1) the smoothing of a grid of ``shape`` runs in: at least 2·radius layers each (so
    the halo at most doubles a slab's work) and about SLAB_CELLS cells; one slab when the grid is small."""
    nz, ny, nx = shape
    layers = max(1, 2 * radius, SLAB_CELLS // max(1, ny * nx))
    return [(z0, min(nz, z0 + layers)) for z0 in range(0, nz, layers)]


def _layers(plane, nx: int | None, lo: int, hi: int) -> np.ndarray:
    """Layers lo..hi of a cld plane as 0/1 bytes: a 0/1 field's own, or packed words (``nx`` given) unpacked."""
    a = np.asarray(plane)[lo:hi]
    if nx is not None:
        return bitplanes.unpack_bytes(a, nx)
    return a.view(np.uint8) if a.dtype == np.bool_ else a.astype(np.uint8, copy=False)


def _window_sums(planes, smoothing: Smoothing, dtype: np.dtype, nx: int | None, lo: int, hi: int) -> np.ndarray:
    """The smoothing sums of layers lo..hi, the grid's edges being zero (only layers a halo away are exact)."""
    wt, ws = smoothing.temporal_weights(), smoothing.spatial_weights()
    s = None
    for w, cld in zip(wt, planes):
        plane = _layers(cld, nx, lo, hi)
        if s is None:           # the first plane starts the sums (no zeros to add to)
            s = np.multiply(plane, dtype.type(w), dtype=dtype)
        elif w == 1:
            s += plane
        else:
            s += np.multiply(plane, dtype.type(w), dtype=dtype)
    if s is None:
        raise ValueError("the smoothing sums need at least one cld plane")
    for axis in (_X, _Y, _Z):
        s = _axis_pass(s, axis, ws)
    return s


def _grid_of(plane, nx: int | None) -> tuple[int, int, int]:
    a = np.asarray(plane)
    return (a.shape[0], a.shape[1], nx if nx is not None else a.shape[2])


def iter_sums(history, smoothing: Smoothing, nx: int | None = None):
    """(z0, z1, sums of layers z0..z1) of :func:`narrow_sums`, a slab at a time (:func:`slabs`)."""
    planes = list(history)[: smoothing.frames]
    if not planes:
        raise ValueError("the smoothing sums need at least one cld plane")
    shape = _grid_of(planes[0], nx)
    dtype, r = sums_dtype(smoothing.total_weight()), smoothing.radius
    for z0, z1 in slabs(shape, r):
        lo, hi = max(0, z0 - r), min(shape[0], z1 + r)
        s = _window_sums(planes, smoothing, dtype, nx, lo, hi)
        yield z0, z1, (s if (lo, hi) == (z0, z1) else s[z0 - lo: z1 - lo])
        del s                               # before the next slab's sums: one slab's scratch at a time


def _volume(parts, nz: int, dtype: np.dtype | None = None) -> np.ndarray:
    """The volume of ``nz`` layers the slabs ``parts`` ((z0, z1, layers) in order) make, in ``dtype`` (default:
    the slabs'), each slab written as it comes.  A single slab this call made is the volume itself; a view (of
    the planes) is copied, so what comes back is never the history's own memory."""
    parts = iter(parts)
    z0, z1, s = next(parts)
    if z1 - z0 == nz and s.base is None:
        return s if dtype is None else s.astype(dtype, copy=False)
    out = np.empty((nz,) + s.shape[1:], s.dtype if dtype is None else dtype)
    out[z0:z1] = s
    del s
    for z0, z1, s in parts:
        out[z0:z1] = s
        del s                               # before the next slab is made
    return out


def narrow_sums(history, smoothing: Smoothing, nx: int | None = None, dtype: np.dtype | None = None) -> np.ndarray:
    """:func:`smoothing_sums` in the narrowest type that holds them (:func:`sums_dtype`), as the passes leave them,
    or in ``dtype`` (one wide enough), written a slab at a time: no second volume of sums to convert them."""
    planes = list(history)[: smoothing.frames]
    nz = np.asarray(planes[0]).shape[0] if planes else 0          # none: iter_sums says so
    return _volume(iter_sums(planes, smoothing, nx), nz, dtype)


#: Largest total weight quantised through a lookup table (one entry per possible sum) instead of 64-bit arithmetic.
QUANTISE_TABLE_MAX = 1 << 20


@functools.lru_cache(maxsize=64)
def quantise_multiplier(total_weight: int, max_value: int) -> tuple[int, int, int] | None:
    """(mul, add, shift) with ``(s·mul + add) >> shift == (s·max + total/2) // total`` for every
    sum s in [0, total] and every ``s·mul + add`` below 2**32, or None if there is none: the
    quantisation as one 32-bit multiply (checked here for every s, not assumed)."""
    if total_weight > QUANTISE_TABLE_MAX:
        return None
    s = np.arange(total_weight + 1, dtype=np.uint64)
    want = (s * np.uint64(max_value) + np.uint64(total_weight // 2)) // np.uint64(total_weight)
    for shift in range(31, -1, -1):
        m = -(-(1 << shift) // total_weight)          # ceil(2**shift / total)
        mul, add = max_value * m, (total_weight // 2) * m
        if total_weight * mul + add >= 1 << 32:
            continue
        if np.array_equal((s * np.uint64(mul) + np.uint64(add)) >> np.uint64(shift), want):
            return mul, add, shift
    return None


def quantise(sums: np.ndarray, total_weight: int, layout: AtlasLayout) -> np.ndarray:
    """Round-to-nearest ``sums / total * max`` in integers: (sums·max + total/2) // total."""
    magic = quantise_multiplier(total_weight, layout.max_value)
    if magic is not None:
        # one 32-bit multiply-add and shift per texel, exact for every possible sum
        mul, add, shift = (np.uint32(v) for v in magic)
        q = np.multiply(sums, mul, dtype=np.uint32)      # sums of any unsigned width, widened once
        q += add
        q >>= shift
        return q.astype(layout.dtype)
    if total_weight <= QUANTISE_TABLE_MAX:
        # the same formula, evaluated once per possible sum (0..total) and looked up
        table = ((np.arange(total_weight + 1, dtype=np.uint64) * np.uint64(layout.max_value) + np.uint64(total_weight // 2))
                 // np.uint64(total_weight)).astype(layout.dtype)
        return table[sums]
    q = (sums.astype(np.uint64) * np.uint64(layout.max_value) + np.uint64(total_weight // 2)) // np.uint64(total_weight)
    return q.astype(layout.dtype)


def density_from_sums(sums: np.ndarray, total_weight: int) -> np.ndarray:
    """Continuous density in [0, 1] as float32: float(sums) · float32(1/total)."""
    return sums.astype(np.float32) * np.float32(1.0 / total_weight)


class SmoothingHistory:
    """What the smoothed atlas of the current tick depends on, and the atlas computed from it.

    ``smoothing`` None means the scene does not smooth: the atlas is the cld
    bit-plane itself (0 or max).  Feed it the cld plane of every tick with
    :meth:`push`; a smoothing change restarts it (:meth:`restart`), on the
    server and on a viewer at the same tick.  Planes are 0/1 fields, or with
    ``nx`` given packed words (proto/bitplanes.py): a viewer keeps them packed,
    32 cells a word, and unpacks a slab at a time while it smooths.
    """

    def __init__(self, smoothing: Smoothing | None, cld: np.ndarray, tick: int, nx: int | None = None) -> None:
        self.smoothing = smoothing
        self.nx = nx
        self.history: deque[np.ndarray] = deque()     # cld planes, newest first
        self.snapshots: list[np.ndarray] | None = None   # spread only: [older, newer] finished sums (snapshot_of)
        self.tick = tick               # the tick of history[0]
        self.published_tick = tick     # tick at which the newer snapshot was finished
        self.restart_tick = tick       # spread jobs count from the first multiple of spread after it
        self.restart(cld, tick)

    @property
    def spread(self) -> int:
        return 1 if self.smoothing is None else self.smoothing.spread

    @property
    def shape(self) -> tuple[int, int, int]:
        """The grid (nz, ny, nx)."""
        return _grid_of(self.history[0], self.nx)

    def restart(self, cld: np.ndarray, tick: int) -> None:
        """Start over as if ``cld`` had been the cloud plane at every past tick."""
        keep = 1 if self.smoothing is None else self.smoothing.history
        self.history = deque([cld.copy()] * keep, maxlen=keep)
        self.tick = self.restart_tick = self.published_tick = tick
        self.snapshots = None
        sm = self.smoothing
        if sm is not None and sm.spread > 1:
            first = self.snapshot_of(list(self.history)[: sm.frames])
            self.snapshots = [first, first]          # older, newer

    def snapshot_of(self, planes) -> np.ndarray:
        """A spread snapshot: the sums of ``planes`` (newest first) in the type the blend of two snapshots
        needs (:func:`sums_dtype` of total · spread), so the atlas of every tick blends them as they are."""
        sm = self.smoothing
        assert sm is not None
        return narrow_sums(planes, sm, self.nx, sums_dtype(sm.total_weight() * sm.spread))

    def push(self, cld: np.ndarray, tick: int) -> None:
        """The cld plane of ``tick`` (the tick just reached); finishes a spread snapshot when one is due."""
        self.history.appendleft(cld)
        self.tick = tick
        sm = self.smoothing
        if sm is None or sm.spread == 1:
            return
        # the snapshot of tick s (a multiple of spread, after the restart) is finished
        # spread - 1 ticks later; the whole-volume sums equal the device's slab-wise ones
        start = tick - (sm.spread - 1)
        if start > self.restart_tick and start % sm.spread == 0:
            assert self.snapshots is not None, "restart() makes the snapshots of a spread window"
            history = list(self.history)[sm.spread - 1: sm.spread - 1 + sm.frames]
            self.snapshots = [self.snapshots[1], self.snapshot_of(history)]
            self.published_tick = tick

    def _blend(self, z0: int, z1: int) -> np.ndarray:
        """Layers z0..z1 of the spread atlas's sums: m + 1 parts of spread toward the newer snapshot."""
        sm = self.smoothing
        assert sm is not None and self.snapshots is not None, "restart() makes the snapshots of a spread window"
        m = min(self.tick - self.published_tick, sm.spread - 1)
        dtype = sums_dtype(sm.total_weight() * sm.spread)
        older, newer = (s[z0:z1] for s in self.snapshots)
        out = np.multiply(older, dtype.type(sm.spread - 1 - m), dtype=dtype)
        out += np.multiply(newer, dtype.type(m + 1), dtype=dtype)
        return out

    def total(self) -> int:
        """What the current tick's sums are out of."""
        sm = self.smoothing
        return 1 if sm is None else sm.total_weight() * sm.spread

    def iter_sums(self):
        """(z0, z1, integer sums of layers z0..z1 in the narrowest type that holds them) of the current tick, a
        slab at a time (:func:`slabs`): the atlas is made from these without the whole volume's sums at once."""
        sm = self.smoothing
        if sm is None:
            for z0, z1 in slabs(self.shape, 0):
                yield z0, z1, _layers(self.history[0], self.nx, z0, z1)
        elif sm.spread > 1:
            for z0, z1 in slabs(self.shape, 0):
                yield z0, z1, self._blend(z0, z1)
        else:
            yield from iter_sums(self.history, sm, self.nx)

    def sums(self, narrow: bool = False) -> tuple[np.ndarray, int]:
        """Integer sums of the current tick's density and the total they are out of: uint32, or with
        ``narrow`` in the narrowest type that holds them (what :meth:`atlas` quantises)."""
        return _volume(self.iter_sums(), self.shape[0], None if narrow else np.dtype(np.uint32)), self.total()

    def atlas(self, layout: AtlasLayout) -> np.ndarray:
        """The flat 3D texture of the current tick, exactly as the server's kernels write it (a slab at a time)."""
        out = np.zeros(layout.shape, layout.dtype)
        total = self.total()
        for z0, _, s in self.iter_sums():
            layout.place(out, z0, quantise(s, total, layout))
            del s
        return out

    def density(self) -> np.ndarray:
        """Continuous density of the current tick in [0, 1], float32 (nz, ny, nx)."""
        return density_from_sums(*self.sums())
