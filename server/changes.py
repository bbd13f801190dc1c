"""Weather changes at run time: one table that turns a change into a new Scene.

Theory of operation
-------------------
A change is a *kind* and an *argument*, the way an admin writes it in a
WeatherChange (``{"wind": [0, 1, 2]}``, ``{"move_ellipsoid": {"id": 1,
"center": [5, 5, 3]}}``).  :data:`CHANGES` maps each kind to a rule
``(scene, ids, arg) -> Change``: it builds the new scene from the scene the
change applies to and runs it through the scene-file validator
(:func:`~flatcloud.server.scene.revalidated`), so a bad change raises (a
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
from dataclasses import replace
from typing import Any, Callable, Iterable, NamedTuple

import numpy as np

from flatcloud.proto.limits import MAX_CHANGE_DEPTH
from flatcloud.server.scene import Effect, Ellipsoid, Scene, SceneError, revalidated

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


def wind(scene: Scene, ids: EllipsoidIds, speeds) -> Change:
    """Wind speeds per layer (cells per tick along +x); one number is one layer."""
    return Change(_changed(scene, "wind", wind=tuple(float(v) for v in np.atleast_1d(speeds))))


def effects(scene: Scene, ids: EllipsoidIds, names) -> Change:
    return Change(_changed(scene, "effects", effects=frozenset(Effect(e) for e in names)))


def set_probabilities(scene: Scene, *, p_ext: float | None = None, p_hum: float | None = None, p_act: float | None = None) -> Scene:
    given = {k: v for k, v in (("p_ext", p_ext), ("p_hum", p_hum), ("p_act", p_act)) if v is not None}
    return _changed(scene, "probabilities", **given)


def probabilities(scene: Scene, ids: EllipsoidIds, given) -> Change:
    """Background probabilities ``{"p_ext": ..., "p_hum": ..., "p_act": ...}``; absent or null ones stay."""
    return Change(set_probabilities(scene, **given))


def _xyz(values, what: str) -> tuple[float, float, float]:
    """An ellipsoid's center or radii; refused as the scene validator refuses them (which would see the same list)."""
    xs = tuple(map(float, values))
    if len(xs) != 3:
        raise SceneError(f"change (ellipsoids): {what}: must be a list of 3 numbers, got {len(xs)}")
    return xs


def add_ellipsoid(scene: Scene, ids: EllipsoidIds, arg) -> Change:
    """``{"center", "radii", "p_ext", "p_hum", "p_act"}``; the change's ``new_id`` names it from then on."""
    center, radii, p = arg["center"], arg["radii"], (arg["p_ext"], arg["p_hum"], arg["p_act"])
    key = ids.new_id()
    by_id = {**ids.by_id, key: Ellipsoid(_xyz(center, "center"), _xyz(radii, "radii"), *p)}
    return _with_ellipsoids(scene, by_id, key)


def move_ellipsoid(scene: Scene, ids: EllipsoidIds, arg) -> Change:
    """``{"id", "center"}``."""
    key, center = int(arg["id"]), arg["center"]
    by_id = dict(ids.by_id)
    by_id[key] = replace(by_id[ids.known(key)], center=_xyz(center, "center"))
    return _with_ellipsoids(scene, by_id)


def remove_ellipsoid(scene: Scene, ids: EllipsoidIds, arg) -> Change:
    """``{"id"}``."""
    key = int(arg["id"])
    by_id = dict(ids.by_id)
    del by_id[ids.known(key)]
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
