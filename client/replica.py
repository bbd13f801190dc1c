"""The viewer's copy of the atlas, kept exact by the hash every frame carries."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.delta import apply_delta, atlas_bytes, atlas_hash, decode_keyframe


@dataclass(frozen=True)
class Applied:
    """What one frame did to the replica."""

    tick: int
    kind: str                   # "keyframe" or "delta"
    tiles: tuple[int, ...]      # slices that changed (all of them for a keyframe)
    hash_ok: bool


class AtlasReplica:
    """The atlas at ``tick``; ``valid`` is False until a keyframe arrives and after any hash mismatch."""

    def __init__(self, layout: AtlasLayout) -> None:
        self.layout = layout
        self.atlas = np.zeros(layout.shape, layout.dtype)
        self.tick: int | None = None
        self.valid = False
        self.raw_bytes = atlas_bytes(layout)

    def apply(self, frame: messages.Keyframe | messages.Delta) -> Applied:
        """Apply a keyframe, or a delta whose base is this replica's tick.

        Raises ProtocolError for malformed payloads (the replica is untouched)
        and ValueError for a delta on another baseline; returns hash_ok=False
        (replica now invalid: ask for a keyframe) when the result is not the
        server's atlas.
        """
        if isinstance(frame, messages.Keyframe):
            self.atlas = decode_keyframe(frame.atlas, self.layout)
            tiles = tuple(range(self.layout.nz))
        else:
            if not self.valid or frame.base_tick != self.tick:
                raise ValueError(f"delta from tick {frame.base_tick} does not apply to replica at tick {self.tick}")
            apply_delta(self.atlas, self.layout, frame.tiles, frame.diffs)
            tiles = frame.tiles
        self.tick = frame.tick
        self.valid = atlas_hash(self.atlas) == frame.atlas_hash
        return Applied(frame.tick, "keyframe" if isinstance(frame, messages.Keyframe) else "delta", tiles, self.valid)
