"""Cell keyframes and cell deltas: the automaton's cloud bit-plane on the wire (sans-I/O).

The cell codec sends what the automaton changed instead of what the smoothing
smeared: a viewer holding the ``cld`` planes of the smoothing window runs the
same integer smoothing as the server and gets the exact atlas.  Formats are
documented in proto/README.md ("Cell codec"); in short, all integers
little-endian:

* **Cell delta** of one tick t → t + 1: ``changes = cld[t+1] XOR wind(cld[t], shifts(t))``
  where ``wind`` shifts layer k along +x by ``shifts(t)[k]`` cells (cells that
  enter from outside the grid are 0) and ``shifts`` is :func:`flatcloud.proto.wind.wind_shifts`.
  One method byte, then the method's body:

  - ``0 XOR``: one zstd frame of the packed changes (the bit-plane layout of
    :mod:`flatcloud.proto.bitplanes`), content size = the plane's bytes.
  - ``1 POSITIONS``: one *stream* of the flat indices ``i + nx·(j + ny·k)`` of the changed cells.
  - ``2 RUNS``: one stream of run lengths over the flat cells: zero-run, one-run − 1,
    zero-run, one-run − 1, ... (an even count; zeros after the last one-run are implied).
  - ``3 SPLIT``: two streams: the changed cells among the *set* cells of the
    shifted base (deaths), numbered by rank among those cells, then the
    changed cells among its clear cells (births), numbered likewise.

  A stream is ``u32 count``, then, if count > 0, ``u32 frame_bytes`` and one
  zstd frame (content size stated) of ``count`` LEB128 varints: the gaps
  ``p[0], p[1] - p[0] - 1, ...`` of a strictly increasing sequence.

* **Cell keyframe**: the planes of the smoothing window and, for spread
  smoothing, which of those ticks the two finished snapshots and the running
  job smooth (the viewer recomputes their integer sums from the planes; see
  :class:`SpreadState`).

Decoding never trusts the sender: every count, length and zstd content size
is checked against the known grid *before* anything is decompressed, and a
position outside the grid is refused (:class:`CellCodecError`, a
:class:`~flatcloud.proto.messages.ProtocolError` with code ``BAD_FRAME`` or
``TOO_LARGE``).
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import zstandard

from flatcloud.proto import bitplanes, limits
from flatcloud.proto.varint_streams import (  # noqa: F401  (CellCodecError, DEFAULT_ZSTD_LEVEL: this module's too)
    DEFAULT_ZSTD_LEVEL, CellCodecError, Reader, checked_decompress, compress_stream, decode_stream, encode_stream, varints,
)

#: Most planes a keyframe may carry: the older snapshot of a spread smoothing is at most 3·spread − 2 ticks old, plus its window.
MAX_KEYFRAME_PLANES = 3 * limits.MAX_SMOOTHING_SPREAD - 2 + limits.MAX_SMOOTHING_FRAMES
#: ``job_age`` meaning "no spread job is running".
NO_JOB = 0xFFFFFFFF

_U32 = struct.Struct("<I")
_KEY_HEAD = struct.Struct("<BH")        # flags, plane count
_SPREAD = struct.Struct("<IIII")        # older_age, newer_age, published_age, job_age


class Method(enum.IntEnum):
    XOR = 0
    POSITIONS = 1
    RUNS = 2
    SPLIT = 3


Shape = tuple[int, int, int]   # (nz, ny, nx)


def _check_shape(shape: Shape) -> tuple[int, int, int]:
    nz, ny, nx = (int(x) for x in shape)
    if min(nz, ny, nx) < 1 or nz * ny * nx > limits.MAX_GRID_CELLS:
        raise ValueError(f"grid {nx}x{ny}x{nz} is not a valid grid (1..{limits.MAX_GRID_CELLS} cells)")
    return nz, ny, nx


# -- wind on packed planes ---------------------------------------------------------

def shift_plane(words: np.ndarray, shifts: Sequence[int] | np.ndarray, nx: int) -> np.ndarray:
    """The wind step on a packed plane: layer k moves ``shifts[k]`` cells along +x; cells entering are 0.

    The NumPy twin of kernels/cl/automaton.cl ``wind`` (and of server/sim/twin.py ``wind``), on words.
    """
    words = np.asarray(words, dtype=np.uint32)
    by_layer = np.asarray(shifts, dtype=np.int64)
    if by_layer.shape != (words.shape[0],):
        raise ValueError(f"{len(by_layer)} shifts for a plane of {words.shape[0]} layers")
    if not by_layer.any():
        return words.copy()
    out = words.copy()
    for k in np.flatnonzero(by_layer):
        s = int(by_layer[k])
        layer = bitplanes.unpack(words[k:k + 1], nx)
        moved = np.zeros_like(layer)
        if abs(s) < nx:
            if s > 0:
                moved[..., s:] = layer[..., :nx - s]
            else:
                moved[..., :nx + s] = layer[..., -s:]
        out[k] = bitplanes.pack(moved)[0]
    return out


# -- varint streams ------------------------------------------------------------------


# -- changes on packed words ------------------------------------------------------------
# A delta's changed cells are applied to the packed plane a chunk at a time: the scratch is the chunk's, never
# one byte per cell of the grid.

def _flip_cells(words: np.ndarray, indices: np.ndarray, nx: int) -> None:
    """XOR the (distinct, increasing) flat cell indices ``indices`` into the packed plane ``words`` (flat)."""
    nxw = bitplanes.words_per_row(nx)
    row, i = np.divmod(indices, nx)
    w = row * nxw + (i >> 5)
    bits = np.left_shift(np.uint32(1), (i & 31).astype(np.uint32))
    first = np.flatnonzero(np.concatenate(([True], w[1:] != w[:-1])))
    words[w[first]] ^= np.bitwise_or.reduceat(bits, first)


def _clear_padding(words: np.ndarray, nx: int) -> None:
    """Zero, in place, the padding bits past ``nx`` in the last word of each row of the flat plane ``words``."""
    words.reshape(-1, bitplanes.words_per_row(nx))[:, -1] &= np.uint32(bitplanes.last_word_mask(nx))


_BYTE_COUNT = np.bitwise_count(np.arange(256, dtype=np.uint8)).astype(np.int64)
#: _NTH_BIT[v, n]: the index of the n-th (0-based) set bit of the byte v.
_NTH_BIT = np.array([[([b for b in range(8) if v >> b & 1] + [0] * 8)[n] for n in range(8)] for v in range(256)],
                    dtype=np.int64)


def _ranked_cells(words: np.ndarray, counts: np.ndarray, ranks: np.ndarray, nx: int) -> np.ndarray:
    """Flat cell indices of the set bits of rank ``ranks`` (increasing) in ``words``, whose running
    ``counts`` of set bits (inclusive, int64) are given: the word by search, then its byte and bit by table."""
    nxw = bitplanes.words_per_row(nx)
    w = np.searchsorted(counts, ranks, side="right")
    k = ranks - (counts[w] - np.bitwise_count(words[w]).astype(np.int64))       # rank among the word's bits
    octets = np.ascontiguousarray(words[w], dtype="<u4").view(np.uint8).reshape(-1, 4)     # bits 0-7 first
    sums = np.cumsum(_BYTE_COUNT[octets], axis=1)
    byte = (sums <= k[:, None]).sum(axis=1)
    rows = np.arange(len(ranks))
    k -= sums[rows, byte] - _BYTE_COUNT[octets[rows, byte]]
    bit = 8 * byte + _NTH_BIT[octets[rows, byte], k]
    return (w // nxw) * nx + (w % nxw) * 32 + bit


def _flip_runs(words: np.ndarray, r: Reader, shape: tuple[int, int, int]) -> None:
    """XOR the one-runs of a RUNS stream into ``words`` (flat).  Each run's two edges toggle a bit of a packed
    marker plane; the running XOR of the markers (within each word by shifts, across words by the words'
    parities) is the change: scratch of two planes, whatever the runs."""
    nz, ny, nx = shape
    n_cells = nz * ny * nx
    marks = np.zeros_like(words)
    p, n, parity = 0, 0, 0              # next cell, values read, whether a one-run comes next
    for values in decode_stream(r, n_cells, "cell delta runs", total=n_cells):
        ones = (np.arange(len(values)) + parity) % 2 == 1
        lengths = values + ones                                         # one-runs are sent minus 1
        ends = p + np.cumsum(lengths)
        if int(ends[-1]) > n_cells:
            raise CellCodecError(f"cell delta runs cover {int(ends[-1])} cells, the grid has {n_cells}")
        edges = np.empty(2 * int(ones.sum()), dtype=np.int64)       # start < end <= the next start: in order
        edges[0::2], edges[1::2] = (ends - lengths)[ones], ends[ones]
        twice = np.zeros(len(edges), dtype=bool)                    # an end that is the next start toggles nothing
        same = edges[1:] == edges[:-1]
        twice[1:] |= same
        twice[:-1] |= same
        edges = edges[~twice & (edges < n_cells)]
        if len(edges):
            _flip_cells(marks, edges, nx)
        p, n, parity = int(ends[-1]), n + len(values), (parity + len(values)) % 2
    if n % 2:
        raise CellCodecError(f"cell delta runs: {n} run lengths, expected zero-run/one-run pairs")
    for shift in (1, 2, 4, 8, 16):                  # bit b: the XOR of the word's marks up to b
        marks ^= marks << np.uint32(shift)
    odd = (marks >> np.uint32(31)).astype(np.uint8)     # each word's parity; padding bits carry no marks
    carry = np.bitwise_xor.accumulate(odd) ^ odd         # the XOR of every mark before the word
    marks[carry == 1] ^= np.uint32(0xFFFFFFFF)
    del odd, carry
    _clear_padding(marks, nx)
    words ^= marks


# -- cell deltas -----------------------------------------------------------------------

class CellCompressor:
    """Encodes cell deltas and keyframes with one zstd level; not thread-safe (one per encoding thread)."""

    def __init__(self, level: int = DEFAULT_ZSTD_LEVEL) -> None:
        if not -7 <= level <= 22:
            raise ValueError(f"zstd level must be in -7..22, got {level}")
        self.level = level
        self._z = zstandard.ZstdCompressor(level=level, write_content_size=True)

    def delta_payloads(self, shifted_base: np.ndarray, new: np.ndarray, nx: int,
                       methods: Sequence[Method] = tuple(Method)) -> dict[Method, bytes]:
        """The payload of each method for the step whose wind-shifted base plane is ``shifted_base``."""
        shifted_base = np.ascontiguousarray(shifted_base, dtype="<u4")
        new = np.ascontiguousarray(new, dtype="<u4")
        if shifted_base.shape != new.shape or new.ndim != 3 or new.shape[2] != bitplanes.words_per_row(nx):
            raise ValueError(f"planes {shifted_base.shape} and {new.shape} do not match a grid {nx} cells wide")
        changes = shifted_base ^ new
        out = {}
        if Method.XOR in methods:
            out[Method.XOR] = bytes([Method.XOR]) + self._z.compress(changes.data)
        if any(m in methods for m in (Method.POSITIONS, Method.RUNS, Method.SPLIT)):
            flat = bitplanes.unpack(changes, nx).ravel()
            pos = np.flatnonzero(flat)
            if Method.POSITIONS in methods:
                out[Method.POSITIONS] = bytes([Method.POSITIONS]) + encode_stream(self._z, pos, self.level)
            if Method.RUNS in methods:
                out[Method.RUNS] = bytes([Method.RUNS]) + self._encode_runs(pos)
            if Method.SPLIT in methods:
                base = bitplanes.unpack(shifted_base, nx).ravel()
                set_cells = np.flatnonzero(base)
                was_set = base[pos]
                deaths = np.searchsorted(set_cells, pos[was_set])
                born = pos[~was_set]
                births = born - np.searchsorted(set_cells, born)
                out[Method.SPLIT] = bytes([Method.SPLIT]) + encode_stream(self._z, deaths, self.level) + encode_stream(self._z, births, self.level)
        return out

    def _encode_runs(self, pos: np.ndarray) -> bytes:
        if pos.size == 0:
            return _U32.pack(0)
        breaks = np.flatnonzero(np.diff(pos) != 1) + 1
        starts = pos[np.concatenate(([0], breaks))]
        ends = pos[np.concatenate((breaks - 1, [len(pos) - 1]))] + 1     # exclusive
        zeros = starts - np.concatenate(([0], ends[:-1]))
        runs = np.empty(2 * len(starts), dtype=np.int64)
        runs[0::2], runs[1::2] = zeros, ends - starts - 1
        frame = compress_stream(self._z, self.level, varints(runs))
        return _U32.pack(len(runs)) + _U32.pack(len(frame)) + frame

    def delta(self, shifted_base: np.ndarray, new: np.ndarray, nx: int,
              methods: Sequence[Method] = (Method.XOR, Method.POSITIONS, Method.SPLIT)) -> bytes:
        """The smallest payload of ``methods`` (ties: the lowest method number)."""
        payloads = self.delta_payloads(shifted_base, new, nx, methods)
        return min(payloads.values(), key=lambda p: (len(p), p[0]))

    def keyframe(self, planes: Sequence[np.ndarray], shifts: Sequence[Sequence[int]], nx: int,
                 spread: "SpreadState | None" = None) -> bytes:
        """Payload of the window ``planes`` (newest first); ``shifts[i]`` is the wind step from
        ``planes[i + 1]`` to ``planes[i]`` (any shifts decode exactly: the true wind makes it small)."""
        if not 1 <= len(planes) <= MAX_KEYFRAME_PLANES:
            raise ValueError(f"a keyframe carries 1..{MAX_KEYFRAME_PLANES} planes, got {len(planes)}")
        if len(shifts) != len(planes) - 1:
            raise ValueError(f"{len(planes)} planes need {len(planes) - 1} wind steps, got {len(shifts)}")
        nz = planes[0].shape[0]
        steps = np.asarray(shifts, dtype="<i4").reshape(len(planes) - 1, nz)[::-1]     # oldest step first
        chron = [np.asarray(p, dtype="<u4") for p in planes[::-1]]
        out = [_KEY_HEAD.pack(1 if spread is not None else 0, len(planes))]
        if spread is not None:
            if spread.older_age + 1 > len(planes) or spread.published_age > spread.older_age:
                raise ValueError(f"{spread} does not fit a keyframe of {len(planes)} planes")
            out.append(_SPREAD.pack(spread.older_age, spread.newer_age, spread.published_age,
                                    NO_JOB if spread.job_age is None else spread.job_age))
        out.append(np.ascontiguousarray(steps).tobytes())
        prev = np.zeros_like(chron[0])
        for n, plane in enumerate(chron):
            base = prev if n == 0 else shift_plane(prev, steps[n - 1], nx)
            record = self.delta(base, plane, nx)
            out.append(_U32.pack(len(record)) + record)
            prev = plane
        return b"".join(out)


def decode_changes(payload: bytes, shape: Shape, shifted_base: np.ndarray) -> np.ndarray:
    """The packed plane ``shifted_base XOR changes`` a delta payload describes (validated first).

    ``shifted_base`` is the viewer's plane of tick t after :func:`shift_plane` with the
    step's shifts; the result is the plane of tick t + 1.  Nothing is decompressed
    before its declared size has been checked against ``shape``.
    """
    nz, ny, nx = _check_shape(shape)
    cells = nz * ny * nx
    words_shape = bitplanes.plane_shape((nz, ny, nx))
    shifted_base = np.asarray(shifted_base, dtype=np.uint32)
    if shifted_base.shape != words_shape:
        raise ValueError(f"base plane {shifted_base.shape} does not match the grid's {words_shape}")
    r = Reader(payload, "cell delta")
    method_byte = r.take(1, "method")[0]
    try:
        method = Method(method_byte)
    except ValueError:
        raise CellCodecError(f"cell delta: unknown method {method_byte} (known: {', '.join(f'{m.value} {m.name}' for m in Method)})") from None
    if method is Method.XOR:
        need = bitplanes.plane_bytes((nz, ny, nx))
        raw = checked_decompress(bytes(r.take(len(r.data) - r.pos, "frame")), need, need, "cell delta xor plane")
        changes = np.frombuffer(raw, dtype="<u4").reshape(words_shape)
        if not bitplanes.padding_clear(changes, nx):
            raise CellCodecError(f"cell delta xor plane sets padding bits past x = {nx}")
        r.end()
        return shifted_base ^ changes
    out = shifted_base.copy()
    flat = out.reshape(-1)
    if method is Method.POSITIONS:
        for pos in decode_stream(r, cells, "cell delta positions"):
            _flip_cells(flat, pos, nx)
        r.end()
    elif method is Method.RUNS:
        _flip_runs(flat, r, (nz, ny, nx))
        r.end()
    else:
        # deaths and births are ranks among the shifted base's set and clear cells, found in its packed words
        base = shifted_base.reshape(-1)
        clear_words = ~base
        _clear_padding(clear_words, nx)
        set_counts = np.cumsum(np.bitwise_count(base), dtype=np.int64)
        set_cells = int(set_counts[-1]) if len(set_counts) else 0
        for ranks in decode_stream(r, set_cells, "cell delta deaths"):
            _flip_cells(flat, _ranked_cells(base, set_counts, ranks, nx), nx)
        del set_counts
        clear_counts = np.cumsum(np.bitwise_count(clear_words), dtype=np.int64)
        for ranks in decode_stream(r, cells - set_cells, "cell delta births"):
            _flip_cells(flat, _ranked_cells(clear_words, clear_counts, ranks, nx), nx)
        r.end()
    return out


def apply_delta(plane: np.ndarray, shape: Shape, shifts: Sequence[int], payload: bytes) -> np.ndarray:
    """The plane of tick t + 1 from the plane of tick t, the step's wind shifts and the cell delta."""
    nz, ny, nx = _check_shape(shape)
    plane = np.asarray(plane, dtype=np.uint32)
    if plane.shape != bitplanes.plane_shape((nz, ny, nx)):
        raise ValueError(f"plane {plane.shape} does not match the grid's {bitplanes.plane_shape((nz, ny, nx))}")
    return decode_changes(payload, shape, shift_plane(plane, shifts, nx))


# -- cell keyframes ------------------------------------------------------------------------

@dataclass(frozen=True)
class SpreadState:
    """Where a spread smoothing stands at the keyframe's tick T, as ages (T minus a tick).

    * ``older_age``, ``newer_age``: ticks of the two finished snapshots; each
      snapshot is the integer smoothing sum of the ``frames`` planes ending at
      its tick (planes before a history restart equal the restart's plane).
    * ``published_age``: when the newer snapshot was published; the atlas
      blends ``m + 1`` parts of spread of the newer one, m = min(published_age, spread − 1).
    * ``job_age``: tick of the snapshot being smoothed now (published at its
      tick + spread − 1), or None when no job runs (just after a restart).
      Later jobs start at every tick that is a multiple of spread.
    """

    older_age: int
    newer_age: int
    published_age: int
    job_age: int | None = None


@dataclass(frozen=True)
class CellKeyframe:
    planes: tuple[np.ndarray, ...]          # newest first, packed (nz, ny, nxw) uint32
    spread: SpreadState | None


def check_spread_state(state: SpreadState, spread: int) -> None:
    """Refuse a state a spread smoothing cannot reach: the snapshots are at most 3·spread − 2
    ticks old, the newer not older than the older, published at or after the newer's tick,
    and a running job started after that publication and less than spread ticks ago."""
    ok = state.published_age <= state.newer_age <= state.older_age <= 3 * spread - 2
    if state.job_age is not None:
        ok = ok and state.job_age < min(state.published_age, spread)
    if not ok:
        raise CellCodecError(f"cell keyframe: impossible spread state {state} for spread {spread}")


def max_keyframe_planes(frames: int, spread: int) -> int:
    """Most planes a keyframe of a window of ``frames`` and ``spread`` carries (the older snapshot at most
    3·spread − 2 ticks back, plus its window; without spread, the window)."""
    return frames if spread == 1 else frames + 3 * spread - 2


def keyframe_planes(frames: int, spread: SpreadState | None) -> int:
    """Planes a keyframe carries: the window, or back to the older snapshot's window."""
    return frames if spread is None else spread.older_age + frames


def decode_keyframe(payload: bytes, shape: Shape, frames: int = 1, spread: int = 1) -> CellKeyframe:
    """Read a cell keyframe for a grid of ``shape`` and the scene's smoothing ``frames``/``spread``
    (no smoothing: frames = spread = 1).  Every size is checked before anything is decompressed."""
    nz, ny, nx = _check_shape(shape)
    if not 1 <= frames <= limits.MAX_SMOOTHING_FRAMES or not 1 <= spread <= limits.MAX_SMOOTHING_SPREAD:
        raise ValueError(f"smoothing frames {frames} / spread {spread} outside the scene limits")
    r = Reader(payload, "cell keyframe")
    flags, count = _KEY_HEAD.unpack(r.take(_KEY_HEAD.size, "header"))
    if flags not in (0, 1):
        raise CellCodecError(f"cell keyframe: unknown flags {flags:#x}")
    if (flags == 1) != (spread > 1):
        raise CellCodecError(f"cell keyframe {'carries' if flags else 'lacks'} a spread state, the scene's spread is {spread}")
    state = None
    if flags:
        older, newer, published, job = _SPREAD.unpack(r.take(_SPREAD.size, "spread state"))
        state = SpreadState(older, newer, published, None if job == NO_JOB else job)
        check_spread_state(state, spread)
    need = keyframe_planes(frames, state)
    if count != need:
        raise CellCodecError(f"cell keyframe carries {count} planes, the scene's smoothing needs {need}")
    steps = np.frombuffer(bytes(r.take(4 * nz * (count - 1), "wind steps")), dtype="<i4").reshape(count - 1, nz)
    prev = np.zeros(bitplanes.plane_shape((nz, ny, nx)), dtype=np.uint32)
    chron = []
    for n in range(count):
        size = r.u32(f"plane {n} size")
        record = bytes(r.take(size, f"plane {n}"))
        base = prev if n == 0 else shift_plane(prev, steps[n - 1], nx)
        prev = decode_changes(record, (nz, ny, nx), base)
        chron.append(prev)
    r.end()
    return CellKeyframe(tuple(chron[::-1]), state)
