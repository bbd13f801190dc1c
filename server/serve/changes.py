"""Weather changes at run time: one table that turns a change into a new Scene.

Theory of operation
-------------------
A change is a *kind* and an *argument*, the way an admin writes it in a
WeatherChange (``{"wind": [0, 1, 2]}``, ``{"move_ellipsoid": {"id": 1,
"center": [5, 5, 3]}}``).  :data:`CHANGES` maps each kind to a rule
``(scene, ids, arg) -> Change``: it builds the new scene from the scene the
change applies to and runs it through the scene-file validator
(:func:`~flatcloud.server.sim.scene.revalidated`), so a bad change raises (a
``SceneError``, ``ValueError``, ``TypeError`` or ``KeyError`` naming the
problem) and changes nothing.  :func:`apply` is the one way in: the
protocol's WeatherChange (``connection.py``, after :func:`parse`) and the
embedding API's ``set_*``/``*_ellipsoid`` methods (``service.py``) both call
it; the service queues the scene it returns for the next tick.

Ellipsoids are named by ids that stay put while others come and go:
:class:`EllipsoidIds` hands them out (the scene's own ellipsoids are
0, 1, ...) and changes only when a change to the ellipsoids was accepted.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from typing import Any, Callable, Iterable, NamedTuple

import numpy as np

from flatcloud.proto.limits import MAX_CHANGE_DEPTH
from flatcloud.server.sim.scene import MAX_RADIUS, MIN_RADIUS, Effect, Ellipsoid, Scene, SceneError, revalidated, show_value

# What a refused change raises; the protocol answers ok=false with the message.
CHANGE_ERRORS = (ValueError, TypeError, KeyError, SceneError)


class EllipsoidIds:
    """The ids of a scene's ellipsoids, as the API and WeatherChange hand them out."""

    def __init__(self, ellipsoids: Iterable[Ellipsoid] = ()) -> None:
        self.by_id: dict[int, Ellipsoid] = dict(enumerate(ellipsoids))
        self._next = itertools.count(len(self.by_id))

    def new_id(self) -> int:
        """A fresh id; never handed out twice, even when the change that drew it is refused."""
        return next(self._next)

    def known(self, key: int) -> int:
        if key not in self.by_id:
            raise KeyError(f"no ellipsoid with id {key} (ids: {sorted(self.by_id)})")
        return key


class Change(NamedTuple):
    scene: Scene                                   # validated
    ellipsoids: dict[int, Ellipsoid] | None = None  # the ids that go with it, when the ellipsoids changed
    new_id: int = -1                               # the id of an added ellipsoid


def _changed(scene: Scene, what: str, **fields) -> Scene:
    return revalidated(replace(scene, **fields), f"change ({what})")   # keeps the name; counts the change


def _with_ellipsoids(scene: Scene, by_id: dict[int, Ellipsoid], new_id: int = -1) -> Change:
    return Change(_changed(scene, "ellipsoids", ellipsoids=tuple(by_id.values())), by_id, new_id)


# -- strict arguments: a change is JSON from the wire; nothing is coerced ("12" is not 12, true is not 1) --------------
# A refusal is a SceneError (as the scene validator's are) naming the field, the value and what is allowed.

def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _number(x, where: str, allowed: str, low: float | None = None, high: float | None = None) -> float:
    """``x`` as a float if it is a finite JSON number within [low, high]; else ValueError naming field, value and range."""
    if not _is_number(x):
        raise SceneError(f"{where}: {show_value(x)} is not a number; {allowed}")
    try:
        value = float(x)
    except OverflowError:                  # an integer of hundreds of digits
        value = math.inf
    if not math.isfinite(value) or (low is not None and value < low) or (high is not None and value > high):
        raise SceneError(f"{where}: {show_value(x)} is out of range; {allowed}")
    return value


def _fields(kind: str, arg, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict:
    """``arg`` as an object with every ``required`` field and no field but those and ``optional``."""
    names = ", ".join(required + optional)
    if not isinstance(arg, dict):
        raise SceneError(f"{kind}: takes an object with the fields {names}, got {show_value(arg)}")
    missing = [k for k in required if k not in arg]
    if missing:
        raise SceneError(f"{kind}: missing field {missing[0]} (fields: {names})")
    unknown = [k for k in arg if k not in required + optional]
    if unknown:
        raise SceneError(f"{kind}: unknown field {show_value(unknown[0])} (fields: {names})")
    return arg


def _xyz(values, where: str, allowed: str, bounds) -> tuple[float, float, float]:
    """An ellipsoid's center or radii: a list of 3 numbers, each within its axis's (low, high)."""
    if not isinstance(values, (list, tuple)) or len(values) != 3:
        raise SceneError(f"{where}: {show_value(values)} is not a list of 3 numbers; {allowed}")
    return tuple(_number(x, f"{where}[{axis}]", allowed, *b) for axis, (x, b) in enumerate(zip(values, bounds)))  # type: ignore[return-value]


def _center(scene: Scene, values, where: str) -> tuple[float, float, float]:
    nx, ny, nz = scene.size
    return _xyz(values, where, f"a center is [x, y, z] in cells inside the grid: 0..{nx - 1}, 0..{ny - 1}, 0..{nz - 1}",
                [(0, n - 1) for n in scene.size])


def _probability(x, where: str) -> float:
    return _number(x, where, "a probability is a number in 0..1", 0.0, 1.0)


def _id(ids: EllipsoidIds, x, where: str) -> int:
    """An ellipsoid id: an integer the ids know (1.0, "0" and true are not ids)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        raise SceneError(f"{where}: {show_value(x)} is not an ellipsoid id; ids are integers, now {sorted(ids.by_id) or 'none'}")
    return ids.known(int(x))


def wind(scene: Scene, ids: EllipsoidIds, speeds) -> Change:
    """Wind speeds per layer (cells per tick along +x); one number is one layer."""
    nx, nz = scene.nx, scene.nz
    allowed = f"wind is a number or a list of 1..{nz} numbers (one per layer), each in -{nx}..{nx} cells per tick"
    values = speeds if isinstance(speeds, (list, tuple)) else [speeds]
    if not 1 <= len(values) <= nz:
        raise SceneError(f"wind: {show_value(speeds)} has {len(values)} values; {allowed}")
    return Change(_changed(scene, "wind", wind=tuple(_number(v, "wind", allowed, -nx, nx) for v in values)))


def effects(scene: Scene, ids: EllipsoidIds, names) -> Change:
    known = ", ".join(e.value for e in Effect)
    if not isinstance(names, (list, tuple)):
        raise SceneError(f"effects: {show_value(names)} is not a list of effect names (known: {known})")
    chosen = set()
    for name in names:
        if name not in {e.value for e in Effect}:
            raise SceneError(f"effects: {show_value(name)} is not an effect (known: {known})")
        chosen.add(Effect(name))
    return Change(_changed(scene, "effects", effects=frozenset(chosen)))


_PROBABILITIES = ("p_ext", "p_hum", "p_act")


def set_probabilities(scene: Scene, *, p_ext: float | None = None, p_hum: float | None = None, p_act: float | None = None) -> Scene:
    given = {k: _probability(v, f"probabilities.{k}") for k, v in zip(_PROBABILITIES, (p_ext, p_hum, p_act)) if v is not None}
    return _changed(scene, "probabilities", **given)


def probabilities(scene: Scene, ids: EllipsoidIds, given) -> Change:
    """Background probabilities ``{"p_ext": ..., "p_hum": ..., "p_act": ...}``; absent or null ones stay."""
    return Change(set_probabilities(scene, **_fields("probabilities", given, (), _PROBABILITIES)))


def add_ellipsoid(scene: Scene, ids: EllipsoidIds, arg) -> Change:
    """``{"center", "radii", "p_ext", "p_hum", "p_act"}``; the change's ``new_id`` names it from then on."""
    arg = _fields("add_ellipsoid", arg, ("center", "radii") + _PROBABILITIES)
    center = _center(scene, arg["center"], "add_ellipsoid.center")
    radii = _xyz(arg["radii"], "add_ellipsoid.radii", f"radii are [rx, ry, rz] in cells, each in {MIN_RADIUS}..{MAX_RADIUS:.0f}",
                 [(MIN_RADIUS, MAX_RADIUS)] * 3)
    p = [_probability(arg[k], f"add_ellipsoid.{k}") for k in _PROBABILITIES]
    key = ids.new_id()
    by_id = {**ids.by_id, key: Ellipsoid(center, radii, *p)}
    return _with_ellipsoids(scene, by_id, key)


def move_ellipsoid(scene: Scene, ids: EllipsoidIds, arg) -> Change:
    """``{"id", "center"}``."""
    arg = _fields("move_ellipsoid", arg, ("id", "center"))
    key = _id(ids, arg["id"], "move_ellipsoid.id")
    by_id = dict(ids.by_id)
    by_id[key] = replace(by_id[key], center=_center(scene, arg["center"], "move_ellipsoid.center"))
    return _with_ellipsoids(scene, by_id)


def remove_ellipsoid(scene: Scene, ids: EllipsoidIds, arg) -> Change:
    """``{"id"}``."""
    key = _id(ids, _fields("remove_ellipsoid", arg, ("id",))["id"], "remove_ellipsoid.id")
    by_id = dict(ids.by_id)
    del by_id[key]
    return _with_ellipsoids(scene, by_id)


CHANGES: dict[str, Callable[[Scene, EllipsoidIds, Any], Change]] = {
    "wind": wind,
    "effects": effects,
    "probabilities": probabilities,
    "add_ellipsoid": add_ellipsoid,
    "move_ellipsoid": move_ellipsoid,
    "remove_ellipsoid": remove_ellipsoid,
}


def apply(kind: str, scene: Scene, ids: EllipsoidIds, arg) -> tuple[Scene, int]:
    """The scene after change ``kind`` with ``arg``, and the new ellipsoid's id (-1 for other kinds).

    ``ids`` is updated only if the change is accepted; a refused change raises one of
    :data:`CHANGE_ERRORS` and changes nothing (but may use up an id).
    """
    rule = CHANGES.get(kind)
    if rule is None:
        raise ValueError(f"unknown change {kind!r} (known: {', '.join(CHANGES)})")
    try:
        change = rule(scene, ids, arg)
    except OverflowError as exc:        # float() of an integer with hundreds of digits
        raise ValueError(f"{kind}: a number is out of range ({exc})") from None
    if change.ellipsoids is not None:
        ids.by_id = change.ellipsoids
    return change.scene, change.new_id


def _finite(text: str) -> float:
    value = float(text)
    if not np.isfinite(value):
        raise ValueError(f"number {text[:40]} is out of range")
    return value


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number a change may hold")


def nesting_depth(text: str) -> int:
    """Deepest nesting of JSON arrays and objects in ``text``, brackets inside strings not counted."""
    depth = deepest = 0
    in_string = escaped = False
    for c in text:
        if in_string:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == '"':
                in_string = False
        elif c == '"':
            in_string = True
        elif c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


def parse(text: str | bytes) -> tuple[str, Any]:
    """A WeatherChange's JSON, ``{"kind": arg}``, as (kind, arg).

    Refused before parsing when nested deeper than ``MAX_CHANGE_DEPTH``; numbers
    must be finite (no NaN, Infinity or 1e999).
    """
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    if nesting_depth(text) > MAX_CHANGE_DEPTH:
        raise ValueError(f"a change may nest arrays and objects at most {MAX_CHANGE_DEPTH} deep")
    change = json.loads(text, parse_float=_finite, parse_constant=_no_constant)
    if not isinstance(change, dict) or len(change) != 1:
        raise ValueError("a change is a JSON object with exactly one key")
    (kind, arg), = change.items()
    return kind, arg
