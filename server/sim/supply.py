"""Supply's skip-sampling tables: host-side layout shared by the device pipeline (server/sim/automaton.py) and its twin.

The supply rule fires each cell of a bit-plane word with its own probability; rather than draw every
cell, a word draws once whether any of its cells fires (:func:`supply_tables`), and the kernel reads its
thresholds either as two full-grid tables or as short per-word profiles (:func:`supply_profiles`).  Both
the OpenCL kernels (kernels/cl/automaton.cl) and the NumPy twin (server/sim/twin.py) read these numbers, so
they live here, in neither.
"""

from __future__ import annotations

import numpy as np

from flatcloud.server.sim.rng import lowbias32
from flatcloud.server.sim.scene import THRESHOLD_ONE


def word_keys(keys: tuple[int, int]) -> tuple[int, int]:
    """Keys of the per-word stream of a supply draw, independent of its per-cell stream."""
    k1, k2 = keys
    return lowbias32(k1 ^ 0x9E3779B9), lowbias32(k2 ^ 0x7F4A7C15)


def supply_tables(thr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(per word, per cell first-hit) thresholds of supply's skip-sampling, from per-cell ones.

    The cells of a bit-plane word (32 along x) fire independently with p_c =
    thr_c / 2^24.  The word's own draw first decides whether any of them fires,
    with q = 1 − Π(1 − p_c); only then are its cells drawn, in order: until
    the first hit, cell b fires with p_b / (1 − Π_{c ≥ b}(1 − p_c)) (the chance
    given that some cell from b on fires), after it with p_b.  Same law, one
    draw per word where nothing happens.  Computed once in float64 and rounded
    to 24-bit integers, which the kernel and this twin both read.
    """
    nz, ny, nx = thr.shape
    nxw = -(-nx // 32)
    padded = np.zeros((nz, ny, nxw * 32), np.float64)
    padded[:, :, :nx] = thr / float(THRESHOLD_ONE)
    p = padded.reshape(nz, ny, nxw, 32)
    miss_from = np.cumprod((1.0 - p)[..., ::-1], axis=-1)[..., ::-1]       # Π_{c ≥ b} (1 − p_c)
    any_from = 1.0 - miss_from
    with np.errstate(divide="ignore", invalid="ignore"):
        first = np.where(p > 0, np.minimum(p / np.where(any_from > 0, any_from, 1.0), 1.0), 0.0)
    word = np.rint(any_from[..., 0] * THRESHOLD_ONE).astype(np.uint32)
    first = np.rint(first * THRESHOLD_ONE).astype(np.uint32).reshape(nz, ny, nxw * 32)[:, :, :nx]
    return word, np.ascontiguousarray(first)


#: Cells of one supply profile: a word's 32 first-hit thresholds, then its 32 cell thresholds.
PROFILE_CELLS = 64


def supply_profiles(thr: np.ndarray, tables=None) -> tuple[np.ndarray, np.ndarray]:
    """Supply's thresholds as per-word profiles: (per word (q, profile), profiles).

    The same numbers as :func:`supply_tables` and ``thr``, laid out for a fired
    word to read one short row instead of two full-grid tables: word w's cells
    b read ``profiles[s, b]`` (first-hit) and ``profiles[s, 32 + b]`` (cell),
    s = ``words[w, 1]``; ``words[w, 0]`` is q's threshold.  Words whose valid
    cells share one threshold (the background outside every ellipsoid) and
    whose rows are equal share one profile; every other word with q > 0 has
    its own, so the table holds only what differs.  Cells past NX read 0, like
    the padding of the tables.  Pure layout: the draws and their outcome are
    those of :func:`supply_variable`, exactly (``profile_thresholds`` reads
    them back).
    """
    word_thr, first_thr = tables if tables is not None else supply_tables(thr)
    nz, ny, nx = thr.shape
    nxw = -(-nx // 32)
    rows = np.zeros((nz, ny, nxw * 32, 2), np.uint32)
    rows[:, :, :nx, 0], rows[:, :, :nx, 1] = first_thr, thr
    rows = rows.reshape(nz, ny, nxw, 32, 2).transpose(0, 1, 2, 4, 3).reshape(-1, PROFILE_CELLS)
    q = word_thr.reshape(-1)
    valid = (np.arange(nxw * 32).reshape(nxw, 32) < nx)          # per word of a row, per cell
    n_valid = valid.sum(axis=1)
    cell = rows[:, 32:].reshape(nz * ny, nxw, 32)
    lo = np.where(valid, cell, np.uint32(0xFFFFFFFF)).min(axis=-1)
    hi = cell.max(axis=-1)
    # a word is uniform when its valid cells share one threshold: its row then depends only on (threshold, cells)
    key = (hi.astype(np.int64) << 6) | np.broadcast_to(n_valid, hi.shape)
    uniform = ((lo == hi) & (q.reshape(nz * ny, nxw) > 0)).reshape(-1)
    key = key.reshape(-1)[uniform]
    keys, first_of, group = np.unique(key, return_index=True, return_inverse=True)
    reps = rows[np.flatnonzero(uniform)[first_of]]
    same = (rows[uniform] == reps[group]).all(axis=1)             # equal rows (always, as the rows are computed alike)
    shared = np.flatnonzero(uniform)[same]
    own = np.flatnonzero((q > 0) & ~np.isin(np.arange(q.size), shared))
    slot = np.zeros(q.size, np.uint32)
    slot[shared] = group[same]
    slot[own] = len(reps) + np.arange(len(own), dtype=np.uint32)
    profiles = np.concatenate([reps, rows[own]]) if len(reps) + len(own) else np.zeros((1, PROFILE_CELLS), np.uint32)
    words = np.stack([q, slot], axis=-1).reshape(nz, ny, nxw, 2)
    return np.ascontiguousarray(words), np.ascontiguousarray(profiles)
