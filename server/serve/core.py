"""The serving core: one weather's frames for every viewer, with no simulation, no socket and no event loop.

Ticks go in, each viewer's next frames come out.  :meth:`ServingCore.push` takes a tick as the simulation made
it (the atlas, the cld plane while the cell codec is on, and the weather change the step into it used) and
encodes it once, whatever the number of viewers: the atlas codec's delta in the
:class:`~flatcloud.server.encode.encoder.DeltaEncoder`, the cell codec's in the
:class:`~flatcloud.server.encode.cell_encoder.CellEncoder`.  It keeps the weather timeline (the first tick of
each weather, as viewers are told it).  :meth:`ServingCore.next_send` answers what a viewer at a baseline, told
the weather of a tick, is sent next: the SceneUpdates of every weather it has not been told up to the frame's
tick, then the frame from its baseline (a cell viewer that may have missed a change the timeline forgot starts
over from a keyframe).

The :class:`~flatcloud.server.serve.service.WeatherService` feeds it from its pipeline in the tick thread and its
connections' senders ask it (``weather_connection.py``); anything else that has ticks (a recording) can do the
same.  The timeline is read by the senders while the tick thread appends: it has its own lock.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.proto.cell_stream import StepRule, settings_of
from flatcloud.server.encode.cell_encoder import CellEncoder
from flatcloud.server.encode.encoder import DeltaEncoder
from flatcloud.server.encode.ring import Encoded
from flatcloud.server.sim.scene import Effect, Scene

#: Codecs a service offers unless told otherwise (``serve --codecs``).
CODECS = (messages.Codec.CELLS, messages.Codec.ATLAS)
#: Weather changes remembered for the viewers that have not been told yet (one at most per tick).
SCENE_TIMELINE = 256


def cells_refusal(scene: Scene) -> str | None:
    """Why the cell codec cannot serve ``scene`` exactly, or None.

    The viewer runs the same integer smoothing (proto/smoothing.py) on 32-bit sums; every setting
    the scene format accepts keeps them below 2³² (server/sim/scene.py), so a loaded scene always
    passes.  A scene built in code past those bounds is served with the atlas codec only.
    """
    sm = scene.smoothing
    if not (0 <= sm.radius <= limits.MAX_SMOOTHING_RADIUS and 1 <= sm.frames <= limits.MAX_SMOOTHING_FRAMES
            and 1 <= sm.spread <= limits.MAX_SMOOTHING_SPREAD):
        return f"smoothing {sm} outside the scene format's bounds"
    if sm.total_weight() * sm.spread >= limits.MAX_SMOOTHING_WEIGHT:
        return f"smoothing {sm} sums weights over the 32-bit limit"
    if not 1 <= len(scene.wind) <= scene.nz or any(abs(v) > scene.nx for v in scene.wind):
        return f"wind {list(scene.wind)} outside the scene format's bounds"
    return None


def step_rule(scene: Scene) -> StepRule:
    """What a cell-codec viewer follows of ``scene`` (the same object its SceneSummary describes)."""
    return StepRule(scene.smoothing if scene.wants(Effect.SMOOTHING) else None,
                    tuple(scene.wind) if scene.wants(Effect.WIND) else None, scene.nz)


def describe(scene: Scene, light: messages.Light, cells: bool = False) -> messages.SceneSummary:
    """``scene`` as the wire describes it; ``cells``: with what a cell-codec viewer needs (else v1's bytes)."""
    return messages.SceneSummary(scene.layout, scene.tick_hz, tuple(sorted(e.value for e in scene.effects)), light, scene.seed,
                                 scene.source, settings_of(scene.smoothing, scene.wind) if cells else None)


def smoothing_restarts(old: Scene, new: Scene) -> bool:
    """Whether the change ``old`` -> ``new`` restarts the smoothing history (Pipeline.set_scene does then)."""
    return (old.wants(Effect.SMOOTHING), old.smoothing) != (new.wants(Effect.SMOOTHING), new.smoothing)


@dataclass(frozen=True)
class Send:
    """One step of a viewer's sender: the weathers to tell it first, (first tick, scene) oldest first, then ``frame``."""

    scenes: tuple[tuple[int, Scene], ...]
    frame: Encoded


class ServingCore:
    """Serve ``scene``'s ticks from ``tick`` (whose atlas is ``atlas``) in ``codecs``.

    ``restart_known``: whether the smoothing history starts at ``tick`` (False after a resume from a checkpoint:
    the cell codec then waits for the next restart it sees).  The cell codec is dropped for a scene it cannot
    serve exactly (:func:`cells_refusal`; ``refusal`` says why).
    """

    def __init__(self, scene: Scene, tick: int, atlas: np.ndarray, *, codecs=CODECS, zstd_level: int = 1,
                 light: messages.Light | None = None, restart_known: bool = True) -> None:
        self.scene = scene
        self.light = light or messages.Light()
        self.codecs = tuple(messages.Codec(c) for c in codecs)
        if not self.codecs or not set(self.codecs) <= {messages.Codec.CELLS, messages.Codec.ATLAS}:
            raise ValueError(f"codecs must be a non-empty list of {messages.Codec.CELLS.name}, {messages.Codec.ATLAS.name}")
        self.refusal = cells_refusal(scene) if messages.Codec.CELLS in self.codecs else None
        if self.refusal is not None:
            self.codecs = tuple(c for c in self.codecs if c is not messages.Codec.CELLS) or (messages.Codec.ATLAS,)
        self.encoder = DeltaEncoder(scene.layout, zstd_level)
        self.encoder.push(tick, atlas)
        #: the cell codec's encoder (its ring grows to whatever window the smoothing of the day needs)
        self.cells = CellEncoder(scene.shape, atlas.nbytes, zstd_level) if messages.Codec.CELLS in self.codecs else None
        self._scenes: deque[tuple[int, Scene]] = deque([(tick, scene)], maxlen=SCENE_TIMELINE)
        self._timeline_lock = threading.Lock()
        self.restart_tick: int | None = tick if restart_known else None   # last smoothing-history restart

    @property
    def tick(self) -> int:
        newest = self.encoder.newest
        assert newest is not None, "the first tick is pushed when the core is made"
        return newest

    # -- ticks in ----------------------------------------------------------------------------
    def push(self, tick: int, atlas: np.ndarray, plane: np.ndarray | None = None, changed: Scene | None = None,
             sent_at_us: int | None = None) -> None:
        """Tick ``tick``: its atlas, its cld plane (None: the cell codec is idle, no viewer wants it), and the new
        scene if the step into it used a changed weather."""
        if changed is not None:
            if smoothing_restarts(self.scene, changed):
                self.restart_tick = tick - 1             # the step from tick - 1 restarted the history
            self.scene = changed
            with self._timeline_lock:
                self._scenes.append((tick, changed))     # the step tick - 1 -> tick used it: before any frame of tick
        self.encoder.push(tick, atlas, sent_at_us)
        if self.cells is not None:
            if plane is not None:
                self.push_cells(tick, plane, sent_at_us)
            elif self.cells.newest is not None:
                self.cells.clear()

    def push_cells(self, tick: int, plane: np.ndarray, sent_at_us: int | None = None) -> None:
        """The cell encoder's push of ``tick`` (the step into it used ``self.scene``; its atlas is pushed already)."""
        scene, cells, digest = self.scene, self.cells, self.encoder.digest(tick)
        assert cells is not None and digest is not None, "cells are pushed only with the cell encoder on and the tick's atlas held"
        shifts = scene.wind_shifts(tick - 1) if scene.wants(Effect.WIND) else np.zeros(scene.nz, np.int32)
        cells.push(tick, plane, shifts, step_rule(scene), self.restart_tick, digest, sent_at_us)

    @property
    def cells_idle(self) -> bool:
        """The cell encoder is on but holds nothing (no cell viewer yet): the first one must :meth:`push_cells`."""
        return self.cells is not None and self.cells.newest is None

    # -- the weather timeline ------------------------------------------------------------------
    def timeline(self) -> list[tuple[int, Scene]]:
        """(first tick, scene) of every weather remembered, oldest first."""
        with self._timeline_lock:
            return list(self._scenes)

    def scene_at(self, tick: int | None) -> tuple[int, Scene]:
        """(first tick, scene) of the weather in force at ``tick`` (the oldest remembered if None or older)."""
        entries = self.timeline()
        if tick is None:
            return entries[0]
        held = [e for e in entries if e[0] <= tick]
        return held[-1] if held else entries[0]

    def scene_updates(self, after: int, upto: int) -> tuple[list[tuple[int, Scene]], bool]:
        """Weather changes with first tick in (after, upto], oldest first, and whether some were forgotten."""
        entries = self.timeline()
        forgotten = len(entries) == self._scenes.maxlen and entries[0][0] > after
        return [e for e in entries if after < e[0] <= upto], forgotten

    def summary(self, scene: Scene | None = None, cells: bool = False) -> messages.SceneSummary:
        """The scene as the wire describes it; ``cells``: with what a cell-codec viewer needs (else v1's bytes)."""
        return describe(scene or self.scene, self.light, cells)

    # -- frames out ----------------------------------------------------------------------------
    def newest_for(self, codec: messages.Codec) -> int | None:
        """The newest tick a viewer of ``codec`` can be brought to."""
        if codec is messages.Codec.CELLS and self.cells is not None:
            return self.cells.newest
        return self.encoder.newest

    def next_send(self, codec: messages.Codec, baseline: int | None, told: int) -> Send | None:
        """What a viewer of ``codec`` at ``baseline`` (None: it needs a keyframe), told the weather of tick ``told``,
        is sent next; None while there is nothing newer for it."""
        cells = codec is messages.Codec.CELLS
        encoder: DeltaEncoder | CellEncoder | None = self.cells if cells else self.encoder
        assert encoder is not None, "a viewer gets the cell codec only while the cell encoder is on"
        enc = encoder.frame_for(baseline)
        if enc is None:
            return None
        updates, forgotten = self.scene_updates(told, enc.tick)
        if forgotten and cells and enc.base_tick is not None:
            enc = encoder.frame_for(None)            # changes it was not told are lost: start over from a keyframe
            if enc is None:
                return None
            updates = [self.scene_at(enc.tick)]
        return Send(tuple(updates), enc)
