"""The tick ring both encoders keep: recent ticks in order, and the frames made for the newest one, shared.

Each codec's encoder (:mod:`~flatcloud.server.encode.encoder` for the atlas codec,
:mod:`~flatcloud.server.encode.cell_encoder` for the cell codec) holds what it needs of each recent tick in a
:class:`TickRing`: at most ``capacity`` ticks, oldest dropped first, and the frames encoded for the newest tick by
base tick (None: its keyframe), so every viewer at that baseline gets the same bytes and each frame is encoded once
a tick.  Adding a tick forgets those frames.  The ring is not locked on its own: its encoder holds :attr:`lock`
around every use (the tick thread pushes while viewer tasks ask for frames).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Encoded:
    """One frame ready to send, shared by every viewer that needs it."""

    tick: int
    base_tick: int | None       # None: a keyframe
    data: bytes                 # the whole Frame
    raw_bytes: int              # atlas bytes it stands for (for compression ratios)


@dataclass
class EncoderStats:
    deltas: int = 0
    keyframes: int = 0
    encode_s: float = 0.0
    bytes_out: int = 0


class TickRing(Generic[T]):
    """Ticks (tick -> the encoder's entry), oldest first, at most ``capacity``; frames for the newest, by base."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.ticks: OrderedDict[int, T] = OrderedDict()
        self.frames: dict[int | None, Encoded] = {}
        self.lock = threading.Lock()

    @property
    def newest(self) -> int | None:
        return next(reversed(self.ticks)) if self.ticks else None

    def add(self, tick: int, entry: T) -> int | None:
        """Hold ``tick``, after the newest; drop the oldest past ``capacity``; returns the tick it follows (None)."""
        newest = self.newest
        if newest is not None and tick <= newest:
            raise ValueError(f"tick {tick} is not after the newest tick held")
        self.ticks[tick] = entry
        while len(self.ticks) > self.capacity:
            self.ticks.popitem(last=False)
        self.frames = {}
        return newest

    def clear(self) -> None:
        self.ticks.clear()
        self.frames = {}

    def __contains__(self, tick: object) -> bool:
        return tick in self.ticks

    def __getitem__(self, tick: int) -> T:
        return self.ticks[tick]

    def get(self, tick: int) -> T | None:
        return self.ticks.get(tick)

    def shared(self, base: int | None, encode) -> Encoded | None:
        """The newest tick's frame from ``base``: made by ``encode()`` once (None: cannot be made yet), then shared."""
        hit = self.frames.get(base)
        if hit is None:
            hit = encode()
            if hit is not None:
                self.frames[base] = hit
        return hit


class RingEncoder(Generic[T]):
    """What both encoders share: their :class:`TickRing` (its lock is theirs), their counters, the newest tick."""

    def __init__(self, capacity: int) -> None:
        self._ring: TickRing[T] = TickRing(capacity)
        self._lock = self._ring.lock
        self.stats = EncoderStats()

    @property
    def capacity(self) -> int:
        return self._ring.capacity

    @property
    def newest(self) -> int | None:
        with self._lock:
            return self._ring.newest
