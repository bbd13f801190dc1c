"""Atlas keyframes and deltas: the byte formats inside Keyframe.atlas and Delta.diffs.

* Raw atlas bytes: the (rows·ny, cols·nx) atlas in row-major order, 1 byte per
  texel (8-bit) or 2 bytes little-endian (16-bit); unused tiles are zero.
* Keyframe payload: one zstd frame of the raw atlas bytes.
* Delta payload: one zstd frame of, for each changed tile in increasing order,
  the tile's ny·nx texels (row-major, as in the volume slice) of
  ``(new - base) mod 2^bits``.
* Atlas hash: BLAKE2b with a 16-byte digest of the raw atlas bytes.

Decoding never trusts the sender: a zstd frame must state its content size,
and that size must equal what the known atlas layout implies, *before*
anything is decompressed (python-zstandard would otherwise allocate whatever
the header claims).
"""

from __future__ import annotations

import hashlib

import numpy as np
import zstandard

from flatcloud.proto import limits
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.messages import ErrorCode, ProtocolError

DEFAULT_ZSTD_LEVEL = 1


def atlas_dtype(layout: AtlasLayout) -> np.dtype:
    return np.dtype("<u1" if layout.bits == 8 else "<u2")


def atlas_bytes(layout: AtlasLayout) -> int:
    h, w = layout.shape
    return h * w * atlas_dtype(layout).itemsize


def tile_bytes(layout: AtlasLayout) -> int:
    return layout.nx * layout.ny * atlas_dtype(layout).itemsize


def atlas_hash(atlas: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(atlas, dtype=atlas.dtype.newbyteorder("<")).data, digest_size=16).digest()


def _checked_decompress(payload: bytes, expected: int, what: str) -> bytes:
    try:
        declared = zstandard.frame_content_size(payload)
    except zstandard.ZstdError:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"{what} is not a zstd frame") from None
    if declared < 0:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"{what}: zstd frame does not state its content size")
    if declared != expected:
        raise ProtocolError(ErrorCode.BAD_FRAME if declared < expected else ErrorCode.TOO_LARGE,
                            f"{what} declares {declared} bytes, the atlas layout needs {expected}")
    try:
        raw = zstandard.ZstdDecompressor().decompress(payload, max_output_size=expected, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"{what}: corrupt zstd data ({exc})") from None
    if len(raw) != expected:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"{what} decompressed to {len(raw)} bytes, expected {expected}")
    return raw


class Compressor:
    """zstd at one level; not thread-safe (one per encoding thread)."""

    def __init__(self, level: int = DEFAULT_ZSTD_LEVEL) -> None:
        self.level = limits.check_zstd_level(level)
        self._z = zstandard.ZstdCompressor(level=level, write_content_size=True)

    def keyframe(self, atlas: np.ndarray) -> bytes:
        return self._z.compress(np.ascontiguousarray(atlas).data)

    def delta(self, base: np.ndarray, new: np.ndarray, layout: AtlasLayout) -> tuple[tuple[int, ...], bytes]:
        """(changed tiles, payload) turning atlas ``base`` into ``new``."""
        old_tiles, new_tiles = layout.unpack(base), layout.unpack(new)
        changed = np.flatnonzero((old_tiles != new_tiles).reshape(layout.nz, -1).any(axis=1))
        diffs = new_tiles[changed] - old_tiles[changed]      # unsigned: wraps mod 2^bits
        return tuple(int(t) for t in changed), self._z.compress(np.ascontiguousarray(diffs, dtype=atlas_dtype(layout)).data)


def decode_keyframe(payload: bytes, layout: AtlasLayout) -> np.ndarray:
    raw = _checked_decompress(payload, atlas_bytes(layout), "keyframe atlas")
    return np.frombuffer(raw, dtype=atlas_dtype(layout)).reshape(layout.shape).astype(layout.dtype)


def apply_delta(atlas: np.ndarray, layout: AtlasLayout, tiles: tuple[int, ...], payload: bytes) -> None:
    """Add a delta's differences to ``atlas`` in place (validated first: on error ``atlas`` is untouched)."""
    if tiles and (tiles[-1] >= layout.nz or tiles[0] < 0):
        raise ProtocolError(ErrorCode.BAD_FRAME, f"delta names tile {tiles[-1] if tiles[-1] >= layout.nz else tiles[0]}, the atlas has tiles 0..{layout.nz - 1}")
    raw = _checked_decompress(payload, len(tiles) * tile_bytes(layout), "delta differences")
    diffs = np.frombuffer(raw, dtype=atlas_dtype(layout)).reshape(len(tiles), layout.ny, layout.nx)
    for tile, diff in zip(tiles, diffs):
        r, c = layout.tile_origin(tile)
        view = atlas[r:r + layout.ny, c:c + layout.nx]
        view += diff.astype(layout.dtype)     # wraps mod 2^bits
