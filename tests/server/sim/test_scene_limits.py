"""Every number is range-checked where it enters a Scene, and a scene's name never outgrows Welcome.

Scene files, dictionaries (checkpoints) and changes at run time all go through one validator; each
refusal is a SceneError naming the file (or "change (...)"), the field and the value, shown bounded.
The lockout this guards against: each change once appended " (changed at run time: ...)" to the name,
and after nine the name passed the 256 bytes a SceneSummary carries, so every viewer refused Welcome.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import fields, replace

import pytest

from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.proto.session import ServerSession, ViewerSession, Violation
from flatcloud.server.sim.scene import (
    MAX_SCENE_NAME_BYTES, MAX_SCENE_NESTING, MIN_TICK_HZ, Effect, Scene, SceneError, load_scene, parse_scene,
    revalidated, scene_from_dict, scene_name, scene_to_dict,
)
from flatcloud.server.serve.service import WeatherService

SOURCE = "scenes/bad.toml"
ELLIPSOID = "[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, 3]\n"


def refused(text: str, source: str = SOURCE) -> str:
    with pytest.raises(SceneError) as info:
        parse_scene(text, source)
    message = str(info.value)
    assert message.startswith(f"{source}: ")
    assert len(message) < 400, "a refusal quotes the value bounded, never whole"
    return message


# -- numbers hundreds (or thousands) of digits long --------------------------------

HUGE = ["9" * 400, "-" + "9" * 400, "0x" + "f" * 5000]      # tomllib reads all three as Python ints

# (TOML with {} for the huge literal, the field the refusal names)
HUGE_FIELDS = [
    ("[grid]\nsize = [{}, 8, 8]", "[grid].size"),
    ("[sim]\nseed = {}", "[sim].seed"),
    ("[sim]\ntick_hz = {}", "[sim].tick_hz"),
    ("[probabilities]\np_ext = {}", "[probabilities].p_ext"),
    ("[probabilities]\np_act = {}", "[probabilities].p_act"),
    ("[[ellipsoids]]\ncenter = [{}, 5, 5]\nradii = [3, 3, 3]", "[[ellipsoids]] #1.center"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, {}, 3]", "[[ellipsoids]] #1.radii"),
    (ELLIPSOID + "p_hum = {}", "[[ellipsoids]] #1.p_hum"),
    ("[wind]\nspeed = [0, {}]", "[wind].speed"),
    ("[wind]\nspeed = {}", "[wind].speed"),
    ("[smoothing]\nradius = {}", "[smoothing].radius"),
    ("[smoothing]\nframes = {}", "[smoothing].frames"),
    ("[smoothing]\nspread = {}", "[smoothing].spread"),
    ("[atlas]\nbits = {}", "[atlas].bits"),
]


@pytest.mark.parametrize("literal", HUGE, ids=["400 digits", "-400 digits", "5000 hex digits"])
@pytest.mark.parametrize("template, field", HUGE_FIELDS, ids=[f for _, f in HUGE_FIELDS])
def test_huge_integers_are_refused_naming_the_field(template, field, literal):
    message = refused(template.format(literal))
    assert field in message
    assert "integer of" in message or ">=" in message     # shown by its size, or refused by a lower bound


def test_an_integer_too_long_for_python_to_read_is_a_scene_error():
    message = refused("[sim]\nseed = " + "9" * 5000)
    assert "not valid TOML" in message and "digits" in message and "set_int_max_str_digits" not in message


# -- floats: inf and nan never get in ----------------------------------------------

FLOAT_FIELDS = [
    ("[sim]\ntick_hz = {}", "[sim].tick_hz"),
    ("[probabilities]\np_hum = {}", "[probabilities].p_hum"),
    ("[[ellipsoids]]\ncenter = [5, {}, 5]\nradii = [3, 3, 3]", "[[ellipsoids]] #1.center"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [{}, 3, 3]", "[[ellipsoids]] #1.radii"),
    (ELLIPSOID + "p_ext = {}", "[[ellipsoids]] #1.p_ext"),
    ("[wind]\nspeed = [{}]", "[wind].speed"),
]


@pytest.mark.parametrize("literal", ["inf", "-inf", "nan", "1e400"])
@pytest.mark.parametrize("template, field", FLOAT_FIELDS, ids=[f for _, f in FLOAT_FIELDS])
def test_non_finite_floats_are_refused(template, field, literal):
    message = refused(template.format(literal))
    assert field in message and "finite" in message


# -- ranges of their own -----------------------------------------------------------

RANGES = [
    ("[sim]\ntick_hz = 1e-9", "[sim].tick_hz", f">= {MIN_TICK_HZ}"),
    (f"[sim]\ntick_hz = {limits.MAX_TICK_HZ * 2}", "[sim].tick_hz", f"<= {limits.MAX_TICK_HZ}"),
    (f"[sim]\nseed = {2**64}", "[sim].seed", f"<= {2**64 - 1}"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [1e-300, 3, 3]", "[[ellipsoids]] #1.radii", "every radius must be in"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, 1e300]", "[[ellipsoids]] #1.radii", "every radius must be in"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, -3]", "[[ellipsoids]] #1.radii", "> 0"),
    (ELLIPSOID + "p_act = 1.0000001", "[[ellipsoids]] #1.p_act", "<= 1"),
    (ELLIPSOID + "p_act = -1e-9", "[[ellipsoids]] #1.p_act", ">= 0"),
    (f"[smoothing]\nframes = {limits.MAX_SMOOTHING_FRAMES + 1}", "[smoothing].frames", f"<= {limits.MAX_SMOOTHING_FRAMES}"),
    ("[smoothing]\nkernel = 3", "[smoothing].kernel", "unknown kernel 3"),
    ('[smoothing]\nkernel = "' + "x" * 100_000 + '"', "[smoothing].kernel", "unknown kernel"),
    ('[sim]\neffects = ["' + "r" * 100_000 + '"]', "[sim].effects", "unknown effect"),
    ('["' + "w" * 100_000 + '"]', "[www", "unknown table"),
    ("\n".join(ELLIPSOID for _ in range(limits.MAX_ELLIPSOIDS + 1)), "[[ellipsoids]]", f"limit of {limits.MAX_ELLIPSOIDS}"),
]


@pytest.mark.parametrize("text, field, what", RANGES, ids=[f"{r[1]}:{r[2][:20]}" for r in RANGES])
def test_values_outside_their_range_are_refused(text, field, what):
    message = refused(text)
    assert field in message and what in message


def test_the_bounds_themselves_are_accepted():
    sc = parse_scene(f"[grid]\nsize = [9, 9, 9]\n[sim]\nseed = {2**64 - 1}\ntick_hz = {MIN_TICK_HZ}\n"
                     "[[ellipsoids]]\ncenter = [0, 8, 4]\nradii = [0.001, 1e6, 2]\np_ext = 0\np_hum = 1\np_act = 1\n")
    assert sc.seed == 2**64 - 1 and sc.tick_hz == MIN_TICK_HZ and sc.ellipsoids[0].radii == (0.001, 1e6, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")               # the smallest radius does not overflow the falloff
        ext, hum, act = sc.probability_fields()
    assert hum.max() == 1.0 and math.isfinite(float(ext.sum()))


def test_a_grid_whose_atlas_is_over_the_keyframe_limit_is_refused(monkeypatch):
    # With today's limits every grid within MAX_GRID_CELLS has an atlas within MAX_ATLAS_BYTES; the check
    # keeps it so if either limit moves.  A 5-layer grid has one unused tile: 6 tiles of 8x8 cells.
    monkeypatch.setattr(limits, "MAX_ATLAS_BYTES", 6 * 8 * 8 - 1)
    message = refused("[grid]\nsize = [8, 8, 5]")
    assert "[grid].size" in message and "atlas" in message
    monkeypatch.setattr(limits, "MAX_ATLAS_BYTES", 6 * 8 * 8)
    assert parse_scene("[grid]\nsize = [8, 8, 5]").layout.shape == (16, 24)


# -- nesting -------------------------------------------------------------------------

@pytest.mark.parametrize("depth", [MAX_SCENE_NESTING + 1, 1000, 5000, 100_000])
@pytest.mark.parametrize("opening, closing", [("[", "]"), ("{a = ", "}")], ids=["arrays", "inline tables"])
def test_toml_nested_thousands_deep_is_refused_naming_the_file(opening, closing, depth):
    message = refused("[grid]\nsize = " + opening * depth + ("1" if "{" in opening else "") + closing * depth)
    assert f"nested more than {MAX_SCENE_NESTING} deep" in message or "[grid].size" in message


@pytest.mark.parametrize("depth", [1000, 5000])
def test_nesting_past_the_parser_gives_the_depth_message(depth):
    message = refused("a = " + "[" * depth + "]" * depth)
    assert f"nested more than {MAX_SCENE_NESTING} deep" in message


def test_a_deep_dictionary_is_refused_without_recursion():
    deep: list = []
    for _ in range(200_000):     # far past Python's recursion limit: built iteratively, checked iteratively
        deep = [deep]
    with pytest.raises(SceneError, match=f"checkpoint.npz: tables and arrays nested more than {MAX_SCENE_NESTING} deep"):
        scene_from_dict({"wind": {"speed": deep}}, "checkpoint.npz")
    with pytest.raises(SceneError, match="checkpoint.npz: a scene is a table of tables"):
        scene_from_dict([1, 2], "checkpoint.npz")


def test_the_schema_fits_in_the_nesting_bound():
    sc = parse_scene(ELLIPSOID)
    assert scene_from_dict(scene_to_dict(sc), "again").ellipsoids == sc.ellipsoids


# -- wind: at most the grid's width per tick ---------------------------------------

@pytest.mark.parametrize("speed", ["3e9", "65", "-64.5", "1e300"])
def test_wind_faster_than_the_grid_is_wide_is_refused_in_a_file(speed):
    message = refused(f"[grid]\nsize = [64, 8, 4]\n[wind]\nspeed = [0, {speed}]")
    assert "[wind].speed" in message and "nx = 64" in message


@pytest.mark.parametrize("v", [64.0, -64.0, 63.999999])
def test_wind_up_to_the_grid_width_is_accepted_and_shifts_fit_int32(v):
    sc = parse_scene(f"[grid]\nsize = [64, 8, 2]\n[wind]\nspeed = [{v!r}]")
    for tick in (0, 1, 2**40, 2**62):
        assert abs(int(sc.wind_shifts(tick)[1])) <= 64


def service(scene: Scene | None = None) -> WeatherService:
    """A service that is never started: changes are validated and queued without a pipeline or a socket."""
    return WeatherService(scene or parse_scene("[grid]\nsize = [16, 12, 6]\n[wind]\nspeed = [0, 1]", "scenes/small.toml"))


def queued(svc: WeatherService) -> Scene:
    return svc._queued_scene


@pytest.mark.parametrize("speeds", [[1e300], [0, 3e9], [17], [float("nan")], [float("inf")]])
def test_wind_faster_than_the_grid_is_refused_as_a_change(speeds):
    svc = service()
    svc.set_wind([2, 3])
    before = queued(svc)
    with pytest.raises(SceneError) as info:
        svc.set_wind(speeds)
    message = str(info.value)
    assert message.startswith(f"wind: {speeds[-1]!r}"[:10]) and "is out of range" in message
    assert message.endswith("wind is a number or a list of 1..6 numbers (one per layer), each in -16..16 cells per tick")
    assert queued(svc) is before            # nothing queued: the tick loop never sees it


def test_a_refused_change_is_answered_by_its_message():
    svc = service()
    with pytest.raises(SceneError, match=r"add_ellipsoid.radii\[0\]: 1e-300 is out of range; radii are \[rx, ry, rz\] in cells, each in 0.001"):
        svc.add_ellipsoid([5, 5, 2], [1e-300, 1, 1], p_ext=0.0, p_hum=0.5, p_act=0.0)
    with pytest.raises(SceneError, match=r"probabilities.p_hum: nan is out of range; a probability is a number in 0..1"):
        svc.set_probabilities(p_hum=float("nan"))


# -- names: bounded, and never grown by changes --------------------------------------

def welcome_round_trip(scene: Scene, svc: WeatherService) -> messages.Welcome:
    """The Welcome a viewer gets for ``scene``, sent and read through the sans-I/O sessions."""
    viewer, server = ViewerSession(viewer_name="test"), ServerSession()
    for data in viewer.data_to_send():
        assert server.receive(data) and not server.closed
    server.accept(messages.Welcome(svc.summary(scene), epoch=1, server="test"))
    events = [e for data in server.data_to_send() for e in viewer.receive(data)]
    assert not any(isinstance(e, Violation) for e in events), events
    assert not viewer.closed and viewer.welcome is not None
    update = messages.decode(messages.encode(messages.SceneUpdate(7, svc.summary(scene))))
    assert update.scene.name == scene.source
    return viewer.welcome


def test_twenty_changes_keep_the_name_and_every_viewer_reads_welcome():
    original = parse_scene("[grid]\nsize = [16, 12, 6]\n" + ELLIPSOID, "scenes/" + "long-name-" * 20 + ".toml")
    svc = service(original)
    for n in range(20):     # every kind of change the service queues, in turn
        match n % 5:
            case 0: svc.set_wind([0, n % 3, 1])
            case 1: svc.set_probabilities(p_ext=0.1 + 0.01 * n)     # extinction may only rise over the ellipsoids
            case 2: key = svc.add_ellipsoid([8, 6, 3], [2, 2, 2], p_ext=0.0, p_hum=0.5, p_act=0.0)
            case 3: svc.move_ellipsoid(key, [9, 6, 3])
            case 4: svc.set_effects(["growth", "wind"] if n % 2 else list(Effect))
    changed = queued(svc)
    assert changed.source == original.source and changed.changes == 20
    assert len(changed.source.encode()) <= MAX_SCENE_NAME_BYTES
    assert changed.wind != original.wind or changed.effects != original.effects
    assert welcome_round_trip(changed, svc).scene.name == original.source


def test_a_name_over_the_limit_fails_welcome_which_is_why_names_are_cut():
    svc = service()
    summary = replace(svc.summary(), name="n" * (MAX_SCENE_NAME_BYTES + 1))
    with pytest.raises(messages.ProtocolError, match="scene name is longer than"):
        messages.decode(messages.encode(messages.Welcome(summary)))
    assert messages.decode(messages.encode(messages.Welcome(replace(summary, name="n" * MAX_SCENE_NAME_BYTES)))).scene.name == "n" * MAX_SCENE_NAME_BYTES


def test_a_scene_file_path_longer_than_the_name_limit_still_serves(tmp_path):
    deep = tmp_path
    for n in range(12):
        deep = deep / f"directory-{n:02d}-ünïcödé"
    deep.mkdir(parents=True)
    path = deep / "the-scene-file.toml"
    path.write_text("[grid]\nsize = [8, 8, 4]\n")
    assert len(str(path).encode()) > MAX_SCENE_NAME_BYTES
    sc = load_scene(path)
    assert len(sc.source.encode()) <= MAX_SCENE_NAME_BYTES and sc.source.endswith("the-scene-file.toml")
    assert sc.source.startswith("…")
    assert welcome_round_trip(sc, service(sc)).scene.name == sc.source
    with pytest.raises(SceneError) as info:      # refusals still name the whole path
        load_scene(path.with_name("missing.toml"))
    assert str(path.with_name("missing.toml")) in str(info.value)


@pytest.mark.parametrize("pad", range(4))
def test_names_are_cut_on_a_character_boundary(pad):
    name = "x" * pad + "€😀é" * 100           # 3-, 4- and 2-byte characters at every alignment
    cut = scene_name(name)
    data = cut.encode("utf-8")
    assert len(data) <= MAX_SCENE_NAME_BYTES and len(data) >= MAX_SCENE_NAME_BYTES - 4
    assert name.endswith(cut[1:]) and cut[0] == "…"
    assert Scene(source=name).source == cut


def test_undecodable_path_bytes_give_a_name_that_encodes():
    sc = Scene(source="scenes/\udcff\udcfe.toml")      # os.fsdecode of bytes that are not UTF-8
    sc.source.encode("utf-8")
    assert sc.source == "scenes/\\udcff\\udcfe.toml"


def test_names_grown_by_earlier_versions_resume_as_the_original():
    grown = "scenes/storm.toml" + " (changed at run time: wind)" * 9 + " (changed at run time: effects)"
    assert len(grown.encode()) > MAX_SCENE_NAME_BYTES
    assert scene_from_dict(scene_to_dict(Scene()), grown).source == "scenes/storm.toml"


def test_revalidated_keeps_the_name_whatever_it_is_told():
    sc = parse_scene("", "scenes/a.toml")
    for _ in range(50):      # the old call site passed the grown name as the source
        sc = revalidated(replace(sc, seed=sc.seed + 1), f"{sc.source} (changed at run time: seed)")
    assert sc.source == "scenes/a.toml" and sc.changes == 50 and sc.seed == 57
    assert sc == parse_scene("[sim]\nseed = 57", "scenes/a.toml")     # the count is not part of the weather


# -- defaults: one home ----------------------------------------------------------------

def test_the_loaders_defaults_are_the_scene_fields():
    loaded, built = parse_scene("", "x"), Scene(source="x")
    for f in fields(Scene):
        assert getattr(loaded, f.name) == getattr(built, f.name), f.name
    assert scene_to_dict(loaded) == scene_to_dict(built)
