"""The viewer's atlas rebuilt from the cell codec: cld planes in, the server's exact atlas out.

Theory of operation
-------------------
A :class:`CellReplica` holds the packed cld plane of its tick and a
:class:`~flatcloud.proto.smoothing.SmoothingHistory` (the very integer
smoothing the server's kernels match), plus the weather timeline it was told:
the Welcome's scene, then each ``SceneUpdate(tick=U)``, which governs the
step U − 1 → U and those after (proto/README.md, "Cell codec stream").

* A **CellKeyframe** at T replaces everything: the planes of the smoothing
  window (and spread state) rebuild the history.
* A **CellDelta** b → t walks the steps: for each step t' → t' + 1 the wind
  shifts of the scene in force at t' + 1, the step's changes, and, when that
  scene changed the smoothing, a history restart at t' (as the server's
  ``Pipeline.set_scene`` does), then the push of the new plane.

Then the atlas is computed once (:meth:`CellReplica.compute_atlas`, the
NumPy smoothing; client/gl_cell_replica.py runs it on the GPU) and its BLAKE2b-128 checked
against the frame's.  Every frame field is checked against the known grid
before anything is decompressed, and the replica changes only when the
whole frame applied and hashed right: a failed frame leaves the last good
atlas in place and ``valid`` False, so nothing from it is ever shown.
:attr:`Applied.tiles` lists the tiles whose texels changed, for the GPU upload.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from flatcloud.client.replica import Applied
from flatcloud.proto import bitplanes, cells
from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.cell_stream import StepRule, history_from_keyframe, restarts
from flatcloud.proto.delta import atlas_bytes, atlas_hash
from flatcloud.proto.smoothing import SmoothingHistory

Weather = tuple[messages.CellSettings, tuple[str, ...]]     # (cell settings, effects) of one scene


def step_bound(shape: tuple[int, int, int]) -> int:
    """Largest cell delta of one step a server may send for ``shape``: the method byte and zstd's bound on
    the xor plane (the server sends the smallest method, never more than that)."""
    n = bitplanes.plane_bytes(shape)
    return 1 + n + (n >> 7) + 1024


def keyframe_bound(shape: tuple[int, int, int], frames: int, spread: int) -> int:
    """Largest cell keyframe for ``shape`` and the scene's window: header, spread state, wind steps and records."""
    planes = cells.max_keyframe_planes(frames, spread)
    return 3 + 16 + 4 * shape[0] * (planes - 1) + planes * (4 + step_bound(shape))


def max_frame_bytes(shape: tuple[int, int, int]) -> int:
    """Largest cell frame a server may send for ``shape``: a CellDelta of the most steps, or a CellKeyframe of the
    largest window the scene format allows, each with the frame's overhead."""
    from flatcloud.proto import limits

    most = max(messages.MAX_CELL_STEPS * (step_bound(shape) + 8),
               keyframe_bound(shape, limits.MAX_SMOOTHING_FRAMES, limits.MAX_SMOOTHING_SPREAD))
    return most + limits.FRAME_OVERHEAD_BYTES


def changed_tiles(layout: AtlasLayout, old: np.ndarray, new: np.ndarray) -> tuple[int, ...]:
    """Slices whose texels differ between two atlases."""
    diff = (old != new).reshape(layout.rows, layout.ny, layout.cols, layout.nx).any(axis=(1, 3)).ravel()[:layout.nz]
    return tuple(int(z) for z in np.flatnonzero(diff))


@dataclass(frozen=True)
class Step:
    """One step ``tick`` → ``tick`` + 1 of a cell delta, decoded: the packed planes before and after it, the
    rule in force at ``tick`` + 1, and whether the smoothing history restarts at ``tick`` (from ``base``) first."""

    tick: int
    rule: StepRule
    base: np.ndarray
    plane: np.ndarray
    restart: bool


class CellReplica:
    """The atlas at ``tick`` kept by the cell codec; ``valid`` is False until a keyframe applies and after any failure.

    Same interface as :class:`~flatcloud.client.replica.AtlasReplica` (``apply``, ``atlas``, ``tick``,
    ``valid``, ``raw_bytes``), plus :meth:`scene_update` for the weather timeline.
    """

    def __init__(self, layout: AtlasLayout, scene: messages.SceneSummary) -> None:
        if scene.cells is None:
            raise ValueError("the cell codec needs a scene summary with cell settings")
        self.layout = layout
        self.shape = (layout.nz, layout.ny, layout.nx)
        self.atlas = np.zeros(layout.shape, layout.dtype)
        self.tick: int | None = None
        self.valid = False
        self.raw_bytes = atlas_bytes(layout)
        self.plane: np.ndarray | None = None          # packed cld at `tick`
        self.history: SmoothingHistory | None = None
        self._weather: Weather = (scene.cells, tuple(scene.effects))   # in force up to the first update
        self._updates: dict[int, Weather] = {}

    # -- the weather timeline ---------------------------------------------------
    def scene_update(self, tick: int, scene: messages.SceneSummary) -> None:
        """``scene`` governs the step ``tick`` − 1 → ``tick`` and later ones."""
        if scene.cells is None:
            raise messages.ProtocolError(messages.ErrorCode.BAD_FRAME, "a scene update for a cell-codec viewer without cell settings")
        if scene.layout != self.layout:
            raise messages.ProtocolError(messages.ErrorCode.BAD_FRAME, "a scene update changed the atlas layout")
        if len(self._updates) >= 1024:
            raise messages.ProtocolError(messages.ErrorCode.BAD_FRAME, "more than 1024 scene updates ahead of the replica")
        self._updates[tick] = (scene.cells, tuple(scene.effects))

    def weather_at(self, tick: int) -> Weather:
        held = [t for t in self._updates if t <= tick]
        return self._updates[max(held)] if held else self._weather

    def rule_at(self, tick: int) -> StepRule:
        settings, effects = self.weather_at(tick)
        return StepRule.of(settings, effects, self.layout.nz)

    def _forget_until(self, tick: int) -> None:
        self._weather = self.weather_at(tick)
        self._updates = {t: w for t, w in self._updates.items() if t > tick}

    # -- frames -------------------------------------------------------------------
    # The smoothing: NumPy here; a GPU replica (client/gl_cell_replica.py) overrides these four.
    def compute_atlas(self, history: SmoothingHistory) -> np.ndarray:
        """The atlas of ``history``'s tick (NumPy; a GPU replica overrides this)."""
        return history.atlas(self.layout)

    def history_of_keyframe(self, rule: StepRule, key: cells.CellKeyframe, tick: int):
        """The smoothing history a decoded cell keyframe at ``tick`` starts."""
        return history_from_keyframe(rule, key, tick, self.layout.nx)

    def walk(self, steps: Iterable[Step]):
        """The history after ``steps`` (decoded lazily, in order), leaving ``self.history`` as it was."""
        assert self.history is not None
        history, nx = _copy_history(self.history), self.layout.nx
        for s in steps:
            if s.restart:
                history = SmoothingHistory(s.rule.smoothing, s.base, s.tick, nx)
            history.push(s.plane, s.tick + 1)
        return history

    def changed_tiles(self, atlas: np.ndarray) -> tuple[int, ...]:
        """Slices whose texels differ between the replica's atlas and ``atlas`` (the next one)."""
        return changed_tiles(self.layout, self.atlas, atlas)

    def apply(self, frame: messages.CellKeyframe | messages.CellDelta) -> Applied:
        """Apply a cell keyframe, or a cell delta whose base is this replica's tick.

        Raises ProtocolError for frames that do not fit the grid or are corrupt and ValueError for a
        delta on another baseline (the replica is untouched, and invalid until a keyframe); returns
        hash_ok=False when the atlas is not the server's (the last good atlas stays, ``valid`` False).
        """
        try:
            if isinstance(frame, messages.CellKeyframe):
                plane, history, kind = self._keyframe(frame)
            else:
                plane, history, kind = self._delta(frame)
        except BaseException:
            self.valid = False
            raise
        atlas = self.compute_atlas(history)
        if atlas_hash(atlas) != frame.atlas_hash:
            self.valid = False
            return Applied(frame.tick, kind, (), False)
        tiles = tuple(range(self.layout.nz)) if kind == "keyframe" else self.changed_tiles(atlas)
        self.atlas, self.plane, self.history, self.tick, self.valid = atlas, plane, history, frame.tick, True
        self._forget_until(frame.tick)
        return Applied(frame.tick, kind, tiles, True)

    def _keyframe(self, frame: messages.CellKeyframe):
        rule = self.rule_at(frame.tick)
        bound = keyframe_bound(self.shape, rule.frames, rule.spread)
        if len(frame.payload) > bound:
            raise cells.CellCodecError(f"cell keyframe of {len(frame.payload)} bytes, the grid and window need at most {bound}",
                                       messages.ErrorCode.TOO_LARGE)
        key = cells.decode_keyframe(frame.payload, self.shape, rule.frames, rule.spread)
        return key.planes[0], self.history_of_keyframe(rule, key, frame.tick), "keyframe"

    def _delta(self, frame: messages.CellDelta):
        if not self.valid or frame.base_tick != self.tick or self.plane is None or self.history is None:
            raise ValueError(f"cell delta from tick {frame.base_tick} does not apply to replica at tick {self.tick}")
        if len(frame.steps) != frame.tick - frame.base_tick:
            raise messages.ProtocolError(messages.ErrorCode.BAD_FRAME, f"cell delta {frame.base_tick} -> {frame.tick} carries {len(frame.steps)} steps")
        bound = step_bound(self.shape)
        for n, step in enumerate(frame.steps):          # every size before anything is decompressed
            if len(step) > bound:
                raise cells.CellCodecError(f"cell delta step {n} of {len(step)} bytes, a step of this grid needs at most {bound}",
                                           messages.ErrorCode.TOO_LARGE)
        last: list[np.ndarray] = [self.plane]

        def steps() -> Iterator[Step]:
            for n, step in enumerate(frame.steps):
                t = frame.base_tick + n
                rule = self.rule_at(t + 1)
                new = cells.apply_delta(last[0], self.shape, rule.shifts(t).tolist(), step)
                yield Step(t, rule, last[0], new, restarts(self.weather_at(t), self.weather_at(t + 1)))
                last[0] = new
        history = self.walk(steps())
        return last[0], history, "delta"


def _copy_history(h: SmoothingHistory) -> SmoothingHistory:
    """A copy whose pushes leave ``h`` as it was (planes and sums are never written in place)."""
    out = SmoothingHistory.__new__(SmoothingHistory)
    out.__dict__.update(h.__dict__)
    out.history = h.history.copy()
    out.snapshots = None if h.snapshots is None else list(h.snapshots)
    return out
