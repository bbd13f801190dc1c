"""The delta encoder: once per tick, whatever the number of viewers.

Quake 3 / Source model.  The encoder keeps a ring of recent atlases.  Each
tick it encodes one Delta (previous tick → this tick) into the bytes of a
whole Frame, which every viewer at that baseline is sent as is.  A viewer at
an older baseline still in the ring gets a delta from its baseline (encoded
once per distinct baseline, cached for the tick); a joiner, a viewer that fell
out of the ring, or one that asked for it gets the tick's keyframe (encoded at
most once per tick).  Memory is bounded by the ring: at most RING_TICKS
atlases and at most RING_BYTES bytes of them.
"""

from __future__ import annotations

import time

import numpy as np

from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.delta import Compressor, atlas_bytes, atlas_hash
from flatcloud.server.encode.ring import Encoded, RingEncoder

RING_TICKS = 64
RING_BYTES = 256 << 20


class DeltaEncoder(RingEncoder[tuple[np.ndarray, bytes, int]]):
    """Thread-safe: the tick thread pushes, viewer tasks ask for frames.  Its ring: tick -> (atlas, hash, sent_at_us)."""

    def __init__(self, layout: AtlasLayout, level: int = 1) -> None:
        super().__init__(max(2, min(RING_TICKS, RING_BYTES // atlas_bytes(layout))))
        self.layout = layout
        self._compressor = Compressor(level)

    def atlas(self, tick: int) -> np.ndarray | None:
        with self._lock:
            entry = self._ring.get(tick)
            return None if entry is None else entry[0]

    def digest(self, tick: int) -> bytes | None:
        """The atlas hash of ``tick`` (None: not held)."""
        with self._lock:
            entry = self._ring.get(tick)
            return None if entry is None else entry[1]

    def push(self, tick: int, atlas: np.ndarray, sent_at_us: int | None = None) -> Encoded | None:
        """Add the atlas of a new tick; encodes the delta from the previous tick (if held)."""
        sent = int(time.time() * 1e6) if sent_at_us is None else sent_at_us
        atlas = np.array(atlas, dtype=self.layout.dtype, copy=True)
        digest = atlas_hash(atlas)
        with self._lock:
            prev = self._ring.add(tick, (atlas, digest, sent))
            return self._encode_locked(prev) if prev is not None and prev in self._ring else None

    def frame_for(self, baseline: int | None) -> Encoded | None:
        """The frame that brings a viewer at ``baseline`` to the newest tick (None: already there)."""
        with self._lock:
            newest = self._ring.newest
            if newest is None or baseline == newest:
                return None
            if baseline is not None and (baseline not in self._ring or baseline > newest):
                baseline = None
            return self._encode_locked(baseline)

    def _encode_locked(self, base: int | None) -> Encoded:
        encoded = self._ring.shared(base, lambda: self._encode(base))
        assert encoded is not None
        return encoded

    def _encode(self, base: int | None) -> Encoded:
        newest = self._ring.newest
        assert newest is not None
        atlas, digest, sent = self._ring[newest]
        t0 = time.perf_counter()
        if base is None:
            data = messages.encode(messages.Keyframe(newest, self._compressor.keyframe(atlas), digest, sent))
            self.stats.keyframes += 1
        else:
            tiles, diffs = self._compressor.delta(self._ring[base][0], atlas, self.layout)
            data = messages.encode(messages.Delta(base, newest, tiles, diffs, digest, sent))
            self.stats.deltas += 1
        self.stats.encode_s += time.perf_counter() - t0
        self.stats.bytes_out += len(data)
        return Encoded(newest, base, data, atlas_bytes(self.layout))
