"""Bit-plane packing: 32 cells of a row per uint32 word, bit b of word w is cell i = 32 w + b.

Shape of a plane: (nz, ny, nxw) with nxw = ceil(nx / 32); the padding bits past
nx are always 0 (the kernels rely on it, and a decoder refuses planes that
break it).  Words are little-endian on the wire.  This is the device layout
(kernels/cl/flatcloud.h): word (w, j, k) at ((k·ny + j)·nxw + w).
"""

from __future__ import annotations

import numpy as np


def words_per_row(nx: int) -> int:
    return -(-nx // 32)


def last_word_mask(nx: int) -> int:
    rem = nx % 32
    return 0xFFFFFFFF if rem == 0 else (1 << rem) - 1


def plane_shape(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """(nz, ny, nx) cells → (nz, ny, nxw) words."""
    nz, ny, nx = shape
    return nz, ny, words_per_row(nx)


def plane_bytes(shape: tuple[int, int, int]) -> int:
    nz, ny, nxw = plane_shape(shape)
    return 4 * nz * ny * nxw


def pack(field: np.ndarray) -> np.ndarray:
    """(nz, ny, nx) bool → (nz, ny, nxw) uint32."""
    nz, ny, nx = field.shape
    padded = np.zeros((nz, ny, words_per_row(nx) * 32), dtype=np.uint8)
    padded[..., :nx] = field
    return np.packbits(padded, axis=-1, bitorder="little").view("<u4")


def unpack(words: np.ndarray, nx: int) -> np.ndarray:
    """(nz, ny, nxw) uint32 → (nz, ny, nx) bool."""
    return unpack_bytes(words, nx).astype(bool)


def unpack_bytes(words: np.ndarray, nx: int) -> np.ndarray:
    """(nz, ny, nxw) uint32 → (nz, ny, nx) uint8 0/1, a view of one unpacked buffer (no copy made to cut the padding)."""
    bits = np.unpackbits(np.ascontiguousarray(words, dtype="<u4").view(np.uint8), axis=-1, bitorder="little")
    return bits[..., :nx]


def padding_clear(words: np.ndarray, nx: int) -> bool:
    """True when every padding bit (past nx in the last word of each row) is 0."""
    return not (np.asarray(words)[..., -1] & np.uint32(~last_word_mask(nx) & 0xFFFFFFFF)).any()
