"""The change table (server/serve/changes.py): each kind gives a validated new Scene; a refused change changes nothing."""

from __future__ import annotations

import pytest

from flatcloud.server.serve import changes
from flatcloud.server.sim.scene import Effect, Ellipsoid
from helpers import small_scene


def test_each_kind_gives_the_new_scene_and_keeps_ids():
    scene = small_scene()
    ids = changes.EllipsoidIds(scene.ellipsoids)
    scene, key = changes.apply("add_ellipsoid", scene, ids, {"center": [5, 5, 3], "radii": [3, 3, 2], "p_ext": 0, "p_hum": 0.5, "p_act": 0.1})
    assert key == 1 and scene.ellipsoids[1] == Ellipsoid((5.0, 5.0, 3.0), (3.0, 3.0, 2.0), 0, 0.5, 0.1)
    scene, none = changes.apply("move_ellipsoid", scene, ids, {"id": 1, "center": [6, 5, 3]})
    assert none == -1 and scene.ellipsoids[1].center == (6.0, 5.0, 3.0)
    scene, _ = changes.apply("remove_ellipsoid", scene, ids, {"id": 0})
    assert scene.ellipsoids == (ids.by_id[1],) and sorted(ids.by_id) == [1]     # id 1 still names the moved one
    scene, _ = changes.apply("wind", scene, ids, [0, 2])
    scene, _ = changes.apply("effects", scene, ids, ["growth", "wind"])
    scene, _ = changes.apply("probabilities", scene, ids, {"p_hum": 0.01, "p_act": None})
    assert scene.wind == (0.0, 2.0) and scene.effects == {Effect.GROWTH, Effect.WIND} and scene.p_hum == 0.01
    assert scene.p_act == small_scene().p_act and scene.source == small_scene().source and scene.changes == 6   # the name never grows


@pytest.mark.parametrize("kind, arg, error, why", [
    ("move_ellipsoid", {"id": 0, "center": [500, 5, 3]}, ValueError,
     r"move_ellipsoid.center\[0\]: 500 is out of range; a center is \[x, y, z\] in cells inside the grid: 0..31, 0..23, 0..11"),
    ("remove_ellipsoid", {"id": 7}, KeyError, r"no ellipsoid with id 7 \(ids: \[0\]\)"),
    ("add_ellipsoid", {"center": [5, 5, 3]}, ValueError, r"add_ellipsoid: missing field radii \(fields: center, radii, p_ext, p_hum, p_act\)"),
    ("add_ellipsoid", {"center": [5, 5, 3], "radii": [2, 2, 0], "p_ext": 0, "p_hum": 0.5, "p_act": 0.1}, ValueError,
     r"add_ellipsoid.radii\[2\]: 0 is out of range; radii are \[rx, ry, rz\] in cells, each in 0.001..1000000"),
    ("add_ellipsoid", {"center": [5, 5, 3], "radii": [2, 2, 2], "p_ext": 0, "p_hum": 0.5, "p_act": 0.1, "colour": 1}, ValueError,
     "add_ellipsoid: unknown field 'colour'"),
    ("effects", ["rain"], ValueError, r"effects: 'rain' is not an effect \(known: growth, extinction, supply, wind, smoothing\)"),
    ("effects", "wind", ValueError, "effects: 'wind' is not a list of effect names"),
    ("wind", [], ValueError, r"wind: \[\] has 0 values; wind is a number or a list of 1..12 numbers \(one per layer\), each in -32..32"),
    ("wind", "12", ValueError, "wind: '12' is not a number; wind is a number or a list of 1..12 numbers"),
    ("wind", True, ValueError, "wind: True is not a number"),
    ("wind", [1, 33], ValueError, "wind: 33 is out of range; .* each in -32..32 cells per tick"),
    ("wind", 10**400, ValueError, "wind: an integer of 1329 bits is out of range"),
    ("move_ellipsoid", {"id": "0", "center": [5, 5, 3]}, ValueError, r"move_ellipsoid.id: '0' is not an ellipsoid id; ids are integers, now \[0\]"),
    ("move_ellipsoid", {"id": 1.9, "center": [5, 5, 3]}, ValueError, "move_ellipsoid.id: 1.9 is not an ellipsoid id"),
    ("remove_ellipsoid", {"id": True}, ValueError, "remove_ellipsoid.id: True is not an ellipsoid id"),
    ("remove_ellipsoid", 0, ValueError, "remove_ellipsoid: takes an object with the fields id, got 0"),
    ("probabilities", {"p_act": "0.1"}, ValueError, r"probabilities.p_act: '0.1' is not a number; a probability is a number in 0..1"),
    ("probabilities", {"p_act": 1.5}, ValueError, r"probabilities.p_act: 1.5 is out of range; a probability is a number in 0..1"),
    ("probabilities", {"p_rain": 1}, ValueError, r"probabilities: unknown field 'p_rain' \(fields: p_ext, p_hum, p_act\)"),
    ("rain", 1, ValueError, "unknown change 'rain' \\(known: wind, effects, probabilities, add_ellipsoid, move_ellipsoid, remove_ellipsoid\\)"),
])
def test_a_refused_change_changes_nothing(kind, arg, error, why):
    scene = small_scene()
    ids = changes.EllipsoidIds(scene.ellipsoids)
    before = dict(ids.by_id)
    with pytest.raises(error, match=why):
        changes.apply(kind, scene, ids, arg)
    assert ids.by_id == before


@pytest.mark.parametrize("text, why", [("[1]", "exactly one key"), ('{"wind": 1, "effects": []}', "exactly one key"), ("{", "Expecting")])
def test_parse_wants_one_kind(text, why):
    with pytest.raises(ValueError, match=why):
        changes.parse(text)
    assert changes.parse('{"wind": [1, 2]}') == ("wind", [1, 2])
