"""Flat 3D texture layout (Harris 2003; Domanski 2006, the seed paper).

A W×H×D volume is stored as one 2D image of ``rows × cols`` tiles, each tile a
W×H slice.  Slice ``z`` sits at tile column ``z mod cols`` and tile row
``z div cols``; ``rows = floor(sqrt(D))`` and ``cols`` is the smallest count
with ``rows * cols >= D``.  There is no gutter: tiles touch, tiles past the
last slice are zero, and a sampler keeps its fetches half a texel inside a
tile.  In array terms (row-major, row 0 first)::

    atlas[row * H + j, col * W + i] == volume[z, j, i]

so the atlas has shape ``(rows * H, cols * W)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AtlasLayout:
    """Where each slice of an ``nx × ny × nz`` volume lives in the flat texture."""

    nx: int
    ny: int
    nz: int
    bits: int = 8

    def __post_init__(self) -> None:
        if min(self.nx, self.ny, self.nz) < 1:
            raise ValueError(f"atlas volume must be at least 1x1x1, got {self.nx}x{self.ny}x{self.nz}")
        if self.bits not in (8, 16):
            raise ValueError(f"atlas depth must be 8 or 16 bits, got {self.bits}")

    @property
    def rows(self) -> int:
        return math.isqrt(self.nz)

    @property
    def cols(self) -> int:
        return -(-self.nz // self.rows)

    @property
    def shape(self) -> tuple[int, int]:
        """Shape of the atlas array: (height, width)."""
        return self.rows * self.ny, self.cols * self.nx

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self.bits == 8 else np.uint16)

    @property
    def max_value(self) -> int:
        return (1 << self.bits) - 1

    def tile_origin(self, z: int) -> tuple[int, int]:
        """(row offset, column offset) in the atlas array of slice ``z``."""
        if not 0 <= z < self.nz:
            raise IndexError(f"slice {z} outside 0..{self.nz - 1}")
        return (z // self.cols) * self.ny, (z % self.cols) * self.nx

    def pack(self, volume: np.ndarray) -> np.ndarray:
        """Lay a ``(nz, ny, nx)`` volume out as an atlas (unused tiles are zero)."""
        if volume.shape != (self.nz, self.ny, self.nx):
            raise ValueError(f"volume shape {volume.shape} does not match layout {(self.nz, self.ny, self.nx)}")
        padded = np.zeros((self.rows * self.cols, self.ny, self.nx), dtype=volume.dtype)
        padded[: self.nz] = volume
        return padded.reshape(self.rows, self.cols, self.ny, self.nx).transpose(0, 2, 1, 3).reshape(self.shape)

    def place(self, atlas: np.ndarray, z0: int, layers: np.ndarray) -> None:
        """Write slices z0.. of a volume (``layers``, shape (n, ny, nx)) into their tiles of ``atlas``."""
        if atlas.shape != self.shape or layers.shape[1:] != (self.ny, self.nx) or not 0 <= z0 <= self.nz - len(layers):
            raise ValueError(f"slices {z0}..{z0 + len(layers)} {layers.shape[1:]} do not fit layout {self.nx}x{self.ny}x{self.nz}")
        for i, layer in enumerate(layers):
            r, c = self.tile_origin(z0 + i)
            atlas[r:r + self.ny, c:c + self.nx] = layer

    def unpack(self, atlas: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`pack`: the ``(nz, ny, nx)`` volume held by an atlas."""
        if atlas.shape != self.shape:
            raise ValueError(f"atlas shape {atlas.shape} does not match layout {self.shape}")
        tiles = atlas.reshape(self.rows, self.ny, self.cols, self.nx).transpose(0, 2, 1, 3)
        return tiles.reshape(self.rows * self.cols, self.ny, self.nx)[: self.nz]
