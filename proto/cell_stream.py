"""The cell codec's bookkeeping shared by the server's cell encoder and every viewer (sans-I/O).

What a cell-codec viewer must agree on with the server, tick by tick
(proto/README.md, "Cell codec stream"):

* **Which scene settings hold for a step.**  ``SceneUpdate(tick=U)`` means the
  step U − 1 → U and every later one use the new settings; the step's wind
  shifts are ``wind_shifts(wind, nz, U − 1)`` when the ``wind`` effect is on,
  else 0.
* **When the smoothing history restarts.**  When an update changes the
  smoothing (the ``smoothing`` effect on/off, or any of radius, frames, kernel,
  spread), both sides restart the history at tick U − 1 with the plane of
  U − 1, then push the plane of U (as ``Pipeline.set_scene`` then ``step`` do).
* **Where a spread smoothing stands** at a tick, given the last restart:
  :func:`spread_state`, the same rule as :meth:`SmoothingHistory.push`.

:func:`keyframe_window` says which planes a cell keyframe carries;
:func:`history_from_keyframe` rebuilds the viewer's :class:`SmoothingHistory`
from one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from flatcloud.proto.cells import CellKeyframe, SpreadState, keyframe_planes
from flatcloud.proto.messages import CellSettings
from flatcloud.proto.smoothing import Smoothing, SmoothingHistory, SmoothingKernel
from flatcloud.proto.wind import layer_fractions, shifts_for


@dataclass(frozen=True)
class StepRule:
    """The settings of a scene that a cell-codec viewer follows: smoothing (None: off) and wind (None: off)."""

    smoothing: Smoothing | None
    wind: tuple[float, ...] | None
    nz: int

    @classmethod
    def of(cls, settings: CellSettings, effects, nz: int) -> "StepRule":
        effects = set(effects)
        sm = Smoothing(settings.radius, settings.frames, SmoothingKernel(settings.kernel), settings.spread)
        return cls(sm if "smoothing" in effects else None, tuple(settings.wind) if "wind" in effects else None, nz)

    def shifts(self, tick: int) -> np.ndarray:
        """Wind shifts of the step ``tick`` → ``tick + 1`` (int32, one per layer)."""
        if self.wind is None:
            return np.zeros(self.nz, dtype=np.int32)
        return shifts_for(_fractions(self.wind, self.nz), tick)

    @property
    def frames(self) -> int:
        return 1 if self.smoothing is None else self.smoothing.frames

    @property
    def spread(self) -> int:
        return 1 if self.smoothing is None else self.smoothing.spread


_FRACTIONS: dict = {}


def _fractions(wind: tuple[float, ...], nz: int):
    key = (wind, nz)
    if key not in _FRACTIONS:
        if len(_FRACTIONS) > 64:
            _FRACTIONS.clear()
        _FRACTIONS[key] = layer_fractions(wind, nz)
    return _FRACTIONS[key]


def restarts(old: tuple[CellSettings, tuple[str, ...]], new: tuple[CellSettings, tuple[str, ...]]) -> bool:
    """Whether a change from scene ``old`` to ``new`` ((settings, effects) each) restarts the smoothing history:
    the smoothing effect switched, or any smoothing setting changed (``Pipeline.set_scene``'s test)."""
    def key(s):
        c, effects = s
        return "smoothing" in effects, c.radius, c.frames, c.kernel, c.spread
    return key(old) != key(new)


def settings_of(smoothing: Smoothing, wind) -> CellSettings:
    """The wire form of a scene's smoothing window and wind speeds (sent even while the effects are off)."""
    return CellSettings(smoothing.radius, smoothing.frames, smoothing.kernel.value, smoothing.spread, tuple(float(v) for v in wind))


def spread_state(spread: int, restart_tick: int, tick: int) -> SpreadState:
    """Where a spread smoothing restarted at ``restart_tick`` stands at ``tick`` (ages = tick − a tick).

    The snapshot of every multiple s of ``spread`` after the restart is finished (published) at
    s + spread − 1 (:meth:`SmoothingHistory.push`); until two are finished the restart's own sums
    stand in for them.
    """
    n, r, t = spread, restart_tick, tick
    newest_done = (t - n + 1) // n * n          # latest multiple of n finished by t
    newer = older = published = r
    if newest_done > r:
        newer, published = newest_done, newest_done + n - 1
        older = newest_done - n if newest_done - n > r else r
    running = t // n * n
    job = t - running if running > r and t - running < n - 1 else None
    return SpreadState(t - older, t - newer, t - published, job)


def keyframe_window(rule: StepRule, restart_tick: int, tick: int) -> tuple[list[int], SpreadState | None]:
    """Ticks of the planes a keyframe at ``tick`` carries, newest first (ticks before the restart read as the
    restart's plane), and the spread state (None without spread)."""
    state = spread_state(rule.spread, restart_tick, tick) if rule.spread > 1 else None
    count = keyframe_planes(rule.frames, state)
    return [max(tick - i, restart_tick) for i in range(count)], state


def history_from_keyframe(rule: StepRule, key: CellKeyframe, tick: int, nx: int) -> SmoothingHistory:
    """The viewer's smoothing history at ``tick`` from a decoded cell keyframe (planes newest first, kept packed)."""
    planes = list(key.planes)
    history = SmoothingHistory(None, planes[0], tick, nx)          # filled in below; no sums computed twice
    history.smoothing = rule.smoothing
    keep = 1 if rule.smoothing is None else rule.smoothing.history
    padded = planes[:keep] + [planes[-1]] * max(0, keep - len(planes))    # planes past the window are never read
    history.history = deque(padded, maxlen=keep)
    history.tick = history.published_tick = history.restart_tick = tick
    history.snapshots = None
    state = key.spread
    if rule.spread > 1:
        assert state is not None and rule.smoothing is not None
        f = rule.smoothing.frames
        history.snapshots = [history.snapshot_of(planes[state.older_age:state.older_age + f]),
                             history.snapshot_of(planes[state.newer_age:state.newer_age + f])]
        history.published_tick = tick - state.published_age
        # a running job started after the restart; without one, no job may start at or before `tick`
        history.restart_tick = tick if state.job_age is None else tick - state.job_age - 1
    return history
