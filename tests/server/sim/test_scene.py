"""Scene files: the documented schema, the built-in default, and a clear refusal for each mistake."""

from __future__ import annotations

import numpy as np
import pytest

from flatcloud.commands import main
from flatcloud.proto import limits
from flatcloud.server.sim.scene import THRESHOLD_ONE, Effect, SceneError, default_scene, load_scene, parse_scene

ISSUE_EXAMPLE = """
[grid]
size = [64, 64, 32]        # nx, ny, nz; z is up

[sim]
seed = 7
tick_hz = 20
effects = ["growth", "extinction", "supply", "wind", "smoothing"]

[probabilities]            # background, outside every ellipsoid
p_ext = 0.1
p_hum = 0.001
p_act = 0.0

[[ellipsoids]]
center = [32, 32, 10]
radii = [20, 16, 6]
p_ext = 0.001
p_hum = 0.2
p_act = 0.01

[wind]
speed = [0, 0, 1, 1]

[smoothing]
radius = 1
frames = 2

[atlas]
bits = 8
"""


def test_contract_example_parses_to_the_fields_it_names():
    sc = parse_scene(ISSUE_EXAMPLE, "example.toml")
    assert sc.size == (64, 64, 32) and sc.seed == 7 and sc.tick_hz == 20
    assert sc.effects == frozenset(Effect)
    assert (sc.p_ext, sc.p_hum, sc.p_act) == (0.1, 0.001, 0.0)
    (e,) = sc.ellipsoids
    assert e.center == (32, 32, 10) and e.radii == (20, 16, 6) and (e.p_ext, e.p_hum, e.p_act) == (0.001, 0.2, 0.01)
    assert sc.wind == (0, 0, 1, 1) and sc.wind_speed(31) == 1
    assert (sc.smoothing.radius, sc.smoothing.frames, sc.atlas_bits) == (1, 2, 8)


def test_default_scene_is_the_contract_example():
    d, ex = default_scene(), parse_scene(ISSUE_EXAMPLE)
    assert (d.size, d.seed, d.effects, d.ellipsoids, d.wind, d.smoothing) == (ex.size, ex.seed, ex.effects, ex.ellipsoids, ex.wind, ex.smoothing)
    assert load_scene(None) == d


def test_missing_tables_take_defaults():
    sc = parse_scene("[grid]\nsize = [4, 5, 6]\n")
    assert sc.size == (4, 5, 6) and sc.effects == frozenset(Effect) and sc.ellipsoids == ()


BAD = [
    ("[grid]\nsize = [64, -1, 32]", "[grid].size", ">= 1"),
    ("[grid]\nsize = [64, 0, 32]", "[grid].size", ">= 1"),
    ("[grid]\nsize = [64, 64]", "[grid].size", "3 integers"),
    ("[grid]\nsize = [64, 64.5, 3]", "[grid].size", "3 integers"),
    (f"[grid]\nsize = [{limits.MAX_GRID_SIDE + 1}, 1, 1]", "[grid].size", "limit"),
    ("[grid]\nsize = [1024, 1024, 1024]", "[grid].size", "over the limit"),
    ('[sim]\neffects = ["growth", "rain"]', "[sim].effects", "unknown effect 'rain'"),
    ('[sim]\neffects = ["wind", "wind"]', "[sim].effects", "listed twice"),
    ("[sim]\ntick_hz = 0", "[sim].tick_hz", "> 0"),
    ("[sim]\ntick_hz = -3", "[sim].tick_hz", "> 0"),
    ("[sim]\nseed = -1", "[sim].seed", ">= 0"),
    ('[sim]\nseed = "seven"', "[sim].seed", "integer"),
    ("[probabilities]\np_ext = 1.5", "[probabilities].p_ext", "<= 1"),
    ("[probabilities]\np_hum = -0.1", "[probabilities].p_hum", ">= 0"),
    ("[probabilities]\np_act = nan", "[probabilities].p_act", "finite"),
    ("[[ellipsoids]]\ncenter = [100, 5, 5]\nradii = [3, 3, 3]", "[[ellipsoids]] #1.center", "outside the grid"),
    ("[[ellipsoids]]\ncenter = [5, 5, -1]\nradii = [3, 3, 3]", "[[ellipsoids]] #1.center", "outside the grid"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 0, 3]", "[[ellipsoids]] #1.radii", "> 0"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]", "[[ellipsoids]] #1.radii", "required"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, 3]\np_hum = 2", "[[ellipsoids]] #1.p_hum", "<= 1"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, 3]\np_ext = 0.5", "[[ellipsoids]] #1.p_ext", "above the background"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, 3]\np_hum = 0.0", "[[ellipsoids]] #1.p_hum", "below the background"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 3, 3]\np_hun = 0.5", "[[ellipsoids]] #1.p_hun", "unknown key"),
    ("[wind]\nspeed = []", "[wind].speed", "at least one"),
    ("[wind]\nspeed = [1, 2, 3, 4]\n[grid]\nsize = [8, 8, 3]", "[wind].speed", "only 3"),
    ('[wind]\nspeed = ["fast"]', "[wind].speed", "number"),
    ("[smoothing]\nradius = -1", "[smoothing].radius", ">= 0"),
    ("[smoothing]\nframes = 0", "[smoothing].frames", ">= 1"),
    (f"[smoothing]\nradius = {limits.MAX_SMOOTHING_RADIUS + 1}", "[smoothing].radius", "<="),
    ('[smoothing]\nkernel = "tent"', "[smoothing].kernel", "unknown kernel"),
    ('[smoothing]\nkernel = "gaussian"\nradius = 6\nframes = 4', "[smoothing]", "32-bit"),
    ("[smoothing]\nspread = 0", "[smoothing].spread", ">= 1"),
    ("[smoothing]\nspread = 17", "[smoothing].spread", "<= 16"),
    ('[smoothing]\nkernel = "gaussian"\nradius = 4\nframes = 8\nspread = 2', "[smoothing]", "less spread"),
    ("[atlas]\nbits = 12", "[atlas].bits", "8 or 16"),
    ("[weather]\nrain = true", "[weather]", "unknown table"),
    ("[grid]\nsize = [8, 8, 8]\nsizes = 3", "[grid].sizes", "unknown key"),
    ("[grid\nsize = [8, 8, 8]", "not valid TOML", ""),
    ("[wind]\nspeed = [3e9]", "[wind].speed", "|speed| must be <= nx = 64"),
    ("[grid]\nsize = [8, 8, 8]\n[wind]\nspeed = [0, -9]", "[wind].speed", "|speed| must be <= nx = 8"),
    ("[sim]\nseed = " + "9" * 300, "[sim].seed", "an integer of 997 bits"),
    ("[sim]\ntick_hz = 1e-300", "[sim].tick_hz", ">= 0.001"),
    ("[[ellipsoids]]\ncenter = [5, 5, 5]\nradii = [3, 1e-200, 3]", "[[ellipsoids]] #1.radii", "every radius must be in"),
    ("[grid]\nsize = " + "[" * 3000 + "]" * 3000, "nested more than", "deep"),
]


@pytest.mark.parametrize("text, field, what", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_each_mistake_is_refused_naming_file_field_and_problem(text, field, what):
    with pytest.raises(SceneError) as info:
        parse_scene(text, "scenes/bad.toml")
    message = str(info.value)
    assert message.startswith("scenes/bad.toml: ")
    assert field in message and what in message


def test_file_level_mistakes(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[grid]")
    with pytest.raises(SceneError, match="not UTF-8"):
        load_scene(binary)
    huge = tmp_path / "huge.toml"
    huge.write_text("#" * (limits.MAX_SCENE_BYTES + 1))
    with pytest.raises(SceneError, match="larger than"):
        load_scene(huge)


@pytest.mark.parametrize("text", [BAD[0][0], BAD[6][0], BAD[15][0], BAD[12][0]])
def test_cli_refuses_bad_scene_before_anything_starts(tmp_path, capsys, text):
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    out, atlas = tmp_path / "state.npz", tmp_path / "atlas.png"
    code = main(["sim", str(scene), "--ticks", "3", "--out", str(out), "--atlas-out", str(atlas)])
    err = capsys.readouterr().err
    assert code == 2
    assert str(scene) in err and "error" in err
    assert not out.exists() and not atlas.exists() and list(tmp_path.iterdir()) == [scene]


HOSTILE = ["[sim]\nseed = " + "9" * 5000, "a = " + "[" * 5000 + "]" * 5000, "[wind]\nspeed = [3e9]", "[sim]\ntick_hz = " + "9" * 400]


@pytest.mark.parametrize("text", HOSTILE, ids=["5000 digits", "nested 5000 deep", "wind 3e9", "tick_hz 400 digits"])
def test_cli_refuses_hostile_scene_with_exit_2_and_no_traceback(tmp_path, capsys, text):
    scene = tmp_path / "hostile.toml"
    scene.write_text(text)
    code = main(["sim", str(scene), "--ticks", "3", "--out", str(tmp_path / "state.npz")])
    err = capsys.readouterr().err
    assert code == 2 and str(scene) in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == [scene]


def test_ellipsoid_falloff_blends_from_centre_value_to_background():
    sc = parse_scene("""
[grid]
size = [41, 21, 11]
[probabilities]
p_ext = 0.2
p_hum = 0.01
p_act = 0.0
[[ellipsoids]]
center = [20, 10, 5]
radii = [10, 5, 3]
p_ext = 0.02
p_hum = 0.5
p_act = 0.1
""")
    ext, hum, act = sc.probability_fields()
    assert hum[5, 10, 20] == pytest.approx(0.5) and ext[5, 10, 20] == pytest.approx(0.02) and act[5, 10, 20] == pytest.approx(0.1)
    assert hum[0, 0, 0] == 0.01 and ext[0, 0, 0] == 0.2 and act[0, 0, 0] == 0.0
    line = hum[5, 10, 20:]          # along +x from the centre to the grid edge
    assert np.all(np.diff(line) <= 0) and line[10] == pytest.approx(0.01)
    d = 0.5                          # half-way out: w = (1 - d^2)^2
    assert hum[5, 10, 25] == pytest.approx(0.01 + (1 - d * d) ** 2 * (0.5 - 0.01))
    thr = sc.thresholds()[1]
    assert thr.dtype == np.uint32 and thr[5, 10, 20] == round(0.5 * THRESHOLD_ONE)


def test_overlapping_ellipsoids_take_the_strongest():
    sc = parse_scene("""
[grid]
size = [20, 5, 5]
[probabilities]
p_hum = 0.0
[[ellipsoids]]
center = [8, 2, 2]
radii = [4, 4, 4]
p_hum = 0.3
[[ellipsoids]]
center = [10, 2, 2]
radii = [4, 4, 4]
p_hum = 0.6
""")
    hum = sc.probability_fields()[1]
    assert hum[2, 2, 10] == pytest.approx(0.6)
    assert hum[2, 2, 8] == pytest.approx(max(0.3, 0.6 * (1 - 0.25) ** 2))


@pytest.mark.parametrize("v, after_300", [(0.0, 0), (1.0, 300), (0.25, 75), (1 / 3, 100), (2.75, 825), (-0.5, -150), (-3.0, -900), (0.1, 30), (0.7, 210)])
def test_fractional_wind_accumulates_exactly(v, after_300):
    sc = parse_scene(f"[grid]\nsize = [8, 8, 2]\n[wind]\nspeed = [{v!r}, 0]")
    shifts = [int(sc.wind_shifts(t)[0]) for t in range(300)]
    assert sum(shifts) == after_300
    assert max(shifts) - min(shifts) <= 1   # spread evenly, never bunched
    assert all(sc.wind_shifts(t)[1] == 0 for t in range(10))
