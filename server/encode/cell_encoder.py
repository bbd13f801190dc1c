"""The cell encoder: the cell codec's frames, once per tick, whatever the number of viewers.

Next to :class:`~flatcloud.server.encode.encoder.DeltaEncoder` (the atlas codec) and
built the same way (Quake 3 / Source model).  While some viewer uses the cell
codec the service pushes, once per tick, the packed cld plane read from the
pipeline, the wind shifts of the step that produced it and the atlas hash.
Each push encodes that one step (tick − 1 → tick) once; a viewer at baseline b
gets a CellDelta carrying the steps b + 1 .. newest (the frame bytes encoded
once per distinct baseline and tick, shared by every viewer there); a joiner,
a viewer whose baseline left the ring, or one that asked for it gets the
tick's CellKeyframe (encoded at most once per tick): the planes of the
smoothing window and, for spread smoothing, the spread state
(:func:`flatcloud.proto.cell_stream.keyframe_window`).

The ring must be contiguous: a push that does not follow the newest tick
(nobody used the codec for a while) starts it over, and no keyframe is made
until the ring holds every plane the window needs (a few ticks after a start;
after a resume from a checkpoint, whose smoothing restart is not known,
until the window lies wholly after the resume).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from flatcloud.proto import bitplanes
from flatcloud.proto import messages
from flatcloud.proto.cell_stream import StepRule, keyframe_window
from flatcloud.proto.cells import CellCompressor, Method, shift_plane
from flatcloud.server.encode.encoder import RING_BYTES
from flatcloud.server.encode.ring import Encoded, RingEncoder

#: Restart tick used when the last smoothing restart is unknown (after a resume): "long ago".
UNKNOWN_RESTART = -(1 << 62)
#: Methods tried per step (RUNS is decoded but measures larger on real states: proto/README.md).
STEP_METHODS = (Method.XOR, Method.POSITIONS, Method.SPLIT)


@dataclass
class _Tick:
    plane: np.ndarray          # packed cld (nz, ny, nxw) uint32
    shifts: np.ndarray         # wind shifts of the step tick - 1 -> tick
    step: bytes | None         # cell delta of that step (None: the previous tick is not held)
    digest: bytes
    sent_at_us: int


class CellEncoder(RingEncoder[_Tick]):
    """Thread-safe: the tick thread pushes, viewer tasks ask for frames."""

    def __init__(self, shape: tuple[int, int, int], raw_bytes: int, level: int = 1, window: int = 0) -> None:
        self.shape: tuple[int, int, int] = (int(shape[0]), int(shape[1]), int(shape[2]))   # (nz, ny, nx)
        self.nx = self.shape[2]
        self.raw_bytes = raw_bytes                        # the atlas bytes a frame stands for
        plane_bytes = bitplanes.plane_bytes(self.shape)
        # deltas of up to MAX_CELL_STEPS steps while the planes fit RING_BYTES, and always the keyframe's window
        self._base_capacity = max(2, window + 1, min(messages.MAX_CELL_STEPS + 1, RING_BYTES // plane_bytes))
        super().__init__(self._base_capacity)
        self._rule: StepRule | None = None
        self._restart = UNKNOWN_RESTART
        # Two compressors: a zstd compressor must never be used by two threads at once (python-zstandard's objects
        # are not thread-safe; sharing one crashed the process).  push() compresses its step outside ``_lock`` (the
        # tick thread; pushes are serialised by the service), frame_for() its keyframes under ``_lock`` (any thread).
        self._step_compressor = CellCompressor(level)
        self._frame_compressor = CellCompressor(level)

    def push(self, tick: int, plane: np.ndarray, shifts, rule: StepRule, restart_tick: int | None, digest: bytes,
             sent_at_us: int | None = None) -> None:
        """The plane of a new tick, made by a step with wind ``shifts`` under ``rule``; ``restart_tick`` is the
        smoothing history's last restart (None: unknown, after a resume).  Encodes the step once."""
        sent = int(time.time() * 1e6) if sent_at_us is None else sent_at_us
        plane = np.array(plane, dtype=np.uint32, copy=True)
        shifts = np.asarray(shifts, dtype=np.int32).copy()
        with self._lock:
            newest = self._ring.newest
            if newest is not None and tick <= newest:
                raise ValueError(f"tick {tick} is not after the newest tick held")
            if newest is not None and tick != newest + 1:
                self._ring.clear()                        # a gap: start over
            prev = self._ring.get(tick - 1)
        step = None
        if prev is not None:
            t0 = time.perf_counter()
            step = self._step_compressor.delta(shift_plane(prev.plane, shifts, self.nx), plane, self.nx, STEP_METHODS)
            self.stats.encode_s += time.perf_counter() - t0
        with self._lock:
            spread_back = 3 * rule.spread - 2 if rule.spread > 1 else 0
            self._ring.capacity = max(self._base_capacity, rule.frames + spread_back + 1)
            self._ring.add(tick, _Tick(plane, shifts, step, digest, sent))
            self._rule, self._restart = rule, UNKNOWN_RESTART if restart_tick is None else restart_tick

    def clear(self) -> None:
        """Forget every tick (no viewer uses the codec any more)."""
        with self._lock:
            self._ring.clear()

    def frame_for(self, baseline: int | None) -> Encoded | None:
        """The frame that brings a viewer at ``baseline`` to the newest tick (None: already there, or no keyframe yet)."""
        with self._lock:
            newest = self._ring.newest
            if newest is None or baseline == newest:
                return None
            if baseline is not None and not self._delta_possible(baseline, newest):
                baseline = None
            return self._ring.shared(baseline, lambda: self._encode(baseline, newest))

    def _encode(self, base: int | None, newest: int) -> Encoded | None:
        t0 = time.perf_counter()
        data = self._delta(base, newest) if base is not None else self._keyframe(newest)
        if data is None:
            return None
        self.stats.encode_s += time.perf_counter() - t0
        self.stats.bytes_out += len(data)
        return Encoded(newest, base, data, self.raw_bytes)

    def _delta_possible(self, base: int, newest: int) -> bool:
        return base < newest and base in self._ring and newest - base <= messages.MAX_CELL_STEPS and \
            all(self._ring[t].step is not None for t in range(base + 1, newest + 1))

    def _delta(self, base: int, newest: int) -> bytes:
        top = self._ring[newest]
        steps = tuple(self._ring[t].step for t in range(base + 1, newest + 1))
        self.stats.deltas += 1
        return messages.encode(messages.CellDelta(base, newest, steps, top.digest, top.sent_at_us))   # type: ignore[arg-type]

    def _keyframe(self, newest: int) -> bytes | None:
        assert self._rule is not None
        ticks, state = keyframe_window(self._rule, self._restart, newest)
        if any(t not in self._ring for t in ticks):
            return None                                   # the ring does not hold the window yet
        planes = [self._ring[t].plane for t in ticks]
        zero = np.zeros(self.shape[0], dtype=np.int32)
        shifts = [(self._ring[a].shifts if a != b else zero).tolist() for a, b in zip(ticks, ticks[1:])]
        top = self._ring[newest]
        payload = self._frame_compressor.keyframe(planes, shifts, self.nx, state)
        self.stats.keyframes += 1
        return messages.encode(messages.CellKeyframe(newest, payload, top.digest, top.sent_at_us))
