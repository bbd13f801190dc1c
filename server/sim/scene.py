"""Scenes: what a weather state is made of, read from TOML and checked whole.

A scene is parsed and validated before anything starts; every mistake raises
:class:`SceneError` whose message names the file, the field and what is wrong.
The derived quantities every implementation shares (probability thresholds,
wind shifts) are computed here once, in integers where the device and the
NumPy twin must agree bit for bit; the smoothing window and its weights live in
:mod:`flatcloud.proto.smoothing`, which viewers share.
"""

from __future__ import annotations

import enum
import functools
import math
import sys
import tomllib
from dataclasses import dataclass, field, replace
from fractions import Fraction
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from flatcloud.core.errors import BadInput
from flatcloud.proto import limits, wind
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import Smoothing, SmoothingKernel

#: Random draws are 24-bit: an event of probability p happens when
#: ``(hash >> 8) < round(p * 2**24)``.  p = 1 is exactly 2**24 and always fires.
THRESHOLD_BITS = 24
THRESHOLD_ONE = 1 << THRESHOLD_BITS

# Bounds the scene's own values need beyond proto/limits.py; every one is checked where a value enters a
# Scene (a file, a dictionary, a change at run time), so nothing downstream sees a value outside them.
#: Longest scene name in UTF-8 bytes: what a SceneSummary may carry (proto/messages.py refuses longer,
#: and a viewer that cannot read Welcome cannot watch).  Longer names are cut, see :func:`scene_name`.
MAX_SCENE_NAME_BYTES = 256
#: Deepest nesting of tables and arrays in a scene document (the schema needs 4: [[ellipsoids]] -> center).
MAX_SCENE_NESTING = 8
#: Slowest tick rate: one tick every 1000 s (a tick period must be a finite number of seconds).
MIN_TICK_HZ = 1e-3
#: Ellipsoid radii in cells: below the minimum the falloff overflows float64; above the maximum the
#: ellipsoid covers any grid uniformly anyway.
MIN_RADIUS = 1e-3
MAX_RADIUS = 1e6


class SceneError(BadInput):
    """A scene file (or dictionary) is malformed; the message says where and why."""


class Effect(str, enum.Enum):
    """The effects a scene can ask for.  What is not listed is not simulated."""

    GROWTH = "growth"          # Dobashi's growth rules (hum -> act -> cld)
    EXTINCTION = "extinction"  # cld' = cld and rnd > p_ext
    SUPPLY = "supply"          # hum' = hum or rnd < p_hum, act' = act or rnd < p_act
    WIND = "wind"              # shift along x by v(k) cells per tick
    SMOOTHING = "smoothing"    # space-time average of cld into a continuous density


@dataclass(frozen=True)
class Ellipsoid:
    """A region of vapour supply and activation.

    ``center`` and ``radii`` are in cells (cell (i, j, k) has its centre at
    (i, j, k)).  With ``d`` the normalised ellipsoidal distance
    ``sqrt(sum(((x - c) / r)**2))``, the weight ``w = (1 - d**2)**2`` for d < 1
    (0 outside) blends each probability from the background (rim) to the
    ellipsoid's value (centre).  Overlapping ellipsoids take the largest
    p_hum/p_act and the smallest p_ext.
    """

    center: tuple[float, float, float]
    radii: tuple[float, float, float]
    p_ext: float
    p_hum: float
    p_act: float


@dataclass(frozen=True)
class Scene:
    size: tuple[int, int, int] = (64, 64, 32)
    seed: int = 7
    tick_hz: float = 20.0
    effects: frozenset[Effect] = frozenset(Effect)
    p_ext: float = 0.1
    p_hum: float = 0.001
    p_act: float = 0.0
    ellipsoids: tuple[Ellipsoid, ...] = ()
    wind: tuple[float, ...] = (0.0,)
    smoothing: Smoothing = field(default_factory=Smoothing)
    atlas_bits: int = 8
    #: The scene's name (its file, usually): bounded, and never grown by changes (see :func:`scene_name`).
    source: str = "<built-in>"
    #: Changes applied at run time since the scene was loaded (:func:`revalidated` counts them); the
    #: weather they made is in the other fields, so two scenes that differ only here are equal.
    changes: int = field(default=0, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "source", scene_name(self.source))

    # -- shapes ---------------------------------------------------------------
    @property
    def nx(self) -> int:
        return self.size[0]

    @property
    def ny(self) -> int:
        return self.size[1]

    @property
    def nz(self) -> int:
        return self.size[2]

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape of every per-cell field: (nz, ny, nx)."""
        return self.nz, self.ny, self.nx

    @property
    def cells(self) -> int:
        return self.nx * self.ny * self.nz

    @property
    def layout(self) -> AtlasLayout:
        return AtlasLayout(self.nx, self.ny, self.nz, self.atlas_bits)

    def wants(self, effect: Effect) -> bool:
        return effect in self.effects

    def with_effects(self, effects) -> "Scene":
        return replace(self, effects=frozenset(Effect(e) for e in effects))

    # -- derived fields shared by the device and the reference -----------------
    def probability_fields(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p_ext, p_hum, p_act) per cell, float64, shape (nz, ny, nx)."""
        k, j, i = np.meshgrid(np.arange(self.nz), np.arange(self.ny), np.arange(self.nx), indexing="ij")
        ext = np.full(self.shape, self.p_ext)
        hum = np.full(self.shape, self.p_hum)
        act = np.full(self.shape, self.p_act)
        for e in self.ellipsoids:
            d2 = ((i - e.center[0]) / e.radii[0]) ** 2 + ((j - e.center[1]) / e.radii[1]) ** 2 + ((k - e.center[2]) / e.radii[2]) ** 2
            w = np.where(d2 < 1.0, (1.0 - d2) ** 2, 0.0)
            np.minimum(ext, self.p_ext + w * (e.p_ext - self.p_ext), out=ext)
            np.maximum(hum, self.p_hum + w * (e.p_hum - self.p_hum), out=hum)
            np.maximum(act, self.p_act + w * (e.p_act - self.p_act), out=act)
        return ext, hum, act

    def thresholds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer thresholds (ext, hum, act), uint32 in [0, 2**24], shape (nz, ny, nx)."""
        return tuple(np.rint(p * THRESHOLD_ONE).astype(np.uint32) for p in self.probability_fields())

    def wind_speed(self, k: int) -> float:
        return self.wind[min(k, len(self.wind) - 1)]

    @functools.cached_property
    def _wind_fractions(self) -> tuple[Fraction, ...]:
        # The nearest fraction with a denominator <= 10**6: 0.3333333333333333 means 1/3.
        return wind.layer_fractions(self.wind, self.nz)

    def wind_shifts(self, tick: int) -> np.ndarray:
        """Integer shift along +x of each layer during the step from ``tick`` to ``tick + 1``.

        Fractional speeds accumulate exactly: a layer moving v cells per tick
        has moved floor(v * t) cells after t ticks, so the step shifts by
        floor(v * (t + 1)) - floor(v * t).  Exact rational arithmetic makes this
        a function of the tick alone (no accumulator to checkpoint).
        """
        return wind.shifts_for(self._wind_fractions, tick)   # the rule lives in the protocol: proto/wind.py

    def wind_moves(self) -> bool:
        return self.wants(Effect.WIND) and any(v != 0 for v in self.wind)

    def act_supply_possible(self) -> bool:
        return self.wants(Effect.SUPPLY) and (self.p_act > 0 or any(e.p_act > 0 for e in self.ellipsoids))


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The scene as the TOML document that describes it (``scene_from_dict`` reads it back)."""
    return {
        "grid": {"size": list(scene.size)},
        "sim": {"seed": scene.seed, "tick_hz": scene.tick_hz, "effects": sorted(e.value for e in scene.effects)},
        "probabilities": {"p_ext": scene.p_ext, "p_hum": scene.p_hum, "p_act": scene.p_act},
        "ellipsoids": [{"center": list(e.center), "radii": list(e.radii), "p_ext": e.p_ext, "p_hum": e.p_hum, "p_act": e.p_act}
                       for e in scene.ellipsoids],
        "wind": {"speed": list(scene.wind)},
        "smoothing": {"radius": scene.smoothing.radius, "frames": scene.smoothing.frames,
                      "kernel": scene.smoothing.kernel.value, "spread": scene.smoothing.spread},
        "atlas": {"bits": scene.atlas_bits},
    }


def revalidated(scene: Scene, change: str = "change") -> Scene:
    """Run a scene built in code by a change at run time through the file validator.

    A refusal names ``change`` where a file's would name the file ("change (wind): [wind].speed: ...").
    The result keeps ``scene``'s name as it is and counts the change in :attr:`Scene.changes`: a name
    that grew with every change would soon be too long for Welcome and lock every viewer out.
    """
    checked = scene_from_dict(scene_to_dict(scene), change)
    return replace(checked, source=scene.source, changes=scene.changes + 1)


#: What names saved by earlier versions (in checkpoints) appended for each change at run time.
_RUNTIME_SUFFIX = " (changed at run time: "


def scene_name(source: str) -> str:
    """``source`` as a scene name: valid UTF-8 of at most :data:`MAX_SCENE_NAME_BYTES` bytes.

    A longer name (a deep path) keeps its end, where the file name is, behind "…", cut on a character
    boundary.  Undecodable path bytes are shown escaped.  The " (changed at run time: …)" tails that
    earlier versions appended to the name, once per change, are dropped, so their checkpoints resume
    under the name of the scene they started from.
    """
    name = str(source).split(_RUNTIME_SUFFIX, 1)[0]
    data = name.encode("utf-8", "backslashreplace")
    if len(data) <= MAX_SCENE_NAME_BYTES:
        return data.decode("utf-8")
    mark = "…"
    tail = data[len(data) - (MAX_SCENE_NAME_BYTES - len(mark.encode("utf-8"))):]
    return mark + tail.decode("utf-8", "ignore")     # "ignore" drops only a character cut at the front


# -- loading -------------------------------------------------------------------

_KNOWN = {
    "grid": {"size"},
    "sim": {"seed", "tick_hz", "effects"},
    "probabilities": {"p_ext", "p_hum", "p_act"},
    "ellipsoids": {"center", "radii", "p_ext", "p_hum", "p_act"},
    "wind": {"speed"},
    "smoothing": {"radius", "frames", "kernel", "spread"},
    "atlas": {"bits"},
}


def default_scene_text() -> str:
    return resources.files("flatcloud.server").joinpath("scenes/default.toml").read_text()


def default_scene() -> Scene:
    return parse_scene(default_scene_text(), source="<built-in default scene>")


def load_scene(path: str | Path | None) -> Scene:
    """Read and validate a scene file; ``None`` gives the built-in default scene."""
    if path is None:
        return default_scene()
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > limits.MAX_SCENE_BYTES:
            raise SceneError(f"{path}: file is {size} bytes, larger than the {limits.MAX_SCENE_BYTES}-byte limit for a scene")
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise SceneError(f"{path}: no such scene file") from None
    except UnicodeDecodeError as exc:
        raise SceneError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise SceneError(f"{path}: cannot read scene file: {exc.strerror}") from None
    return parse_scene(text, source=str(path))


def parse_scene(text: str, source: str = "<string>") -> Scene:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:      # tomllib recurses per level of [ and {: thousands deep exhaust the stack
        raise SceneError(f"{source}: {_TOO_DEEP}") from None
    except ValueError:          # tomllib's int() of a literal over sys.get_int_max_str_digits() digits
        raise SceneError(f"{source}: not valid TOML: an integer has more than {sys.get_int_max_str_digits()} digits") from None
    return scene_from_dict(doc, source)


_TOO_DEEP = f"tables and arrays nested more than {MAX_SCENE_NESTING} deep (a scene needs 4)"


def _too_deep(doc: Any) -> bool:
    """Whether ``doc`` nests dicts and lists deeper than :data:`MAX_SCENE_NESTING` (iteratively: no recursion)."""
    stack = [(doc, 1)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, (dict, list, tuple)):
            if depth > MAX_SCENE_NESTING:
                return True
            stack.extend((y, depth + 1) for y in (x.values() if isinstance(x, dict) else x))
    return False


#: The one home of every default a scene file may leave out: the fields of Scene (and of its Smoothing).
_DEFAULT = Scene()


def scene_from_dict(doc: dict[str, Any], source: str = "<dict>") -> Scene:
    v = _Validator(source)
    if _too_deep(doc):
        raise SceneError(f"{source}: {_TOO_DEEP}")
    if not isinstance(doc, dict):
        raise SceneError(f"{source}: a scene is a table of tables, got {show_value(doc)}")
    d = _DEFAULT
    for key, value in doc.items():
        if key not in _KNOWN:
            v.fail(f"[{_clip(str(key))}]", f"unknown table (known: {', '.join(sorted(_KNOWN))})")
        tables = value if key == "ellipsoids" else [value]
        if key == "ellipsoids" and not isinstance(value, list):
            v.fail("[[ellipsoids]]", "must be an array of tables ([[ellipsoids]])")
        for n, table in enumerate(tables):
            where = f"[[ellipsoids]] #{n + 1}" if key == "ellipsoids" else f"[{key}]"
            if not isinstance(table, dict):
                v.fail(where, "must be a table")
            for sub in table:
                if sub not in _KNOWN[key]:
                    v.fail(f"{where}.{_clip(str(sub))}", f"unknown key (known: {', '.join(sorted(_KNOWN[key]))})")

    grid = doc.get("grid", {})
    size = v.int_list(grid, "grid", "size", 3, minimum=1, default=list(d.size))
    if max(size) > limits.MAX_GRID_SIDE:
        v.fail("[grid].size", f"{show_value(size)} has a side over the limit of {limits.MAX_GRID_SIDE} cells")
    if math.prod(size) > limits.MAX_GRID_CELLS:
        v.fail("[grid].size", f"{size} is {math.prod(size)} cells, over the limit of {limits.MAX_GRID_CELLS}")

    sim = doc.get("sim", {})
    seed = v.integer(sim, "sim", "seed", default=d.seed, minimum=0, maximum=2**64 - 1)
    tick_hz = v.number(sim, "sim", "tick_hz", default=d.tick_hz, minimum=0.0, exclusive_min=True, maximum=limits.MAX_TICK_HZ)
    if tick_hz < MIN_TICK_HZ:
        v.fail("[sim].tick_hz", f"must be >= {MIN_TICK_HZ} (one tick every {1 / MIN_TICK_HZ:.0f} s), got {show_value(tick_hz)}")
    effect_names = sim.get("effects", sorted(e.value for e in d.effects))
    if not isinstance(effect_names, list) or not all(isinstance(e, str) for e in effect_names):
        v.fail("[sim].effects", f"must be a list of effect names, got {show_value(effect_names)}")
    effects = set()
    for name in effect_names:
        try:
            effect = Effect(name)
        except ValueError:
            v.fail("[sim].effects", f"unknown effect {show_value(name)} (known: {', '.join(e.value for e in Effect)})")
        if effect in effects:
            v.fail("[sim].effects", f"effect {name!r} is listed twice")
        effects.add(effect)

    probs = doc.get("probabilities", {})
    bg = {p: v.probability(probs, "probabilities", p, default=getattr(d, p)) for p in ("p_ext", "p_hum", "p_act")}

    ellipsoids = []
    raw = doc.get("ellipsoids", [])
    if len(raw) > limits.MAX_ELLIPSOIDS:
        v.fail("[[ellipsoids]]", f"{len(raw)} ellipsoids, over the limit of {limits.MAX_ELLIPSOIDS}")
    for n, table in enumerate(raw):
        where = f"ellipsoids #{n + 1}"
        center = v.num_list(table, where, "center", 3)
        radii = v.num_list(table, where, "radii", 3, minimum=0.0, exclusive_min=True)
        if not all(MIN_RADIUS <= r <= MAX_RADIUS for r in radii):
            v.fail(f"[[ellipsoids]] #{n + 1}.radii", f"{show_value(radii)}: every radius must be in {MIN_RADIUS}..{MAX_RADIUS:.0f} cells")
        for axis, (c, extent) in enumerate(zip(center, size)):
            if not 0 <= c <= extent - 1:
                v.fail(f"[[ellipsoids]] #{n + 1}.center", f"{show_value(center)} lies outside the grid {size} (axis {'xyz'[axis]} must be in 0..{extent - 1})")
        p = {name: v.probability(table, where, name, default=bg[name]) for name in ("p_ext", "p_hum", "p_act")}
        if p["p_ext"] > bg["p_ext"]:
            v.fail(f"[[ellipsoids]] #{n + 1}.p_ext", f"{p['p_ext']} is above the background {bg['p_ext']}: an ellipsoid lowers extinction toward its centre")
        for name in ("p_hum", "p_act"):
            if p[name] < bg[name]:
                v.fail(f"[[ellipsoids]] #{n + 1}.{name}", f"{p[name]} is below the background {bg[name]}: an ellipsoid raises {name} toward its centre")
        ellipsoids.append(Ellipsoid(tuple(center), tuple(radii), **p))

    wind_t = doc.get("wind", {})
    speed = wind_t.get("speed", list(d.wind))
    if isinstance(speed, (int, float)) and not isinstance(speed, bool):
        speed = [speed]
    wind = v.num_list({"speed": speed}, "wind", "speed", None)
    if not wind:
        v.fail("[wind].speed", "needs at least one value")
    if len(wind) > size[2]:
        v.fail("[wind].speed", f"has {len(wind)} layers but the grid has only {size[2]}")
    for x in wind:      # faster would carry every cell out of the grid in one tick (and overflow the shifts)
        if abs(x) > size[0]:
            v.fail("[wind].speed", f"{show_value(x)} is faster than the grid is wide: |speed| must be <= nx = {size[0]} cells per tick")

    sm = doc.get("smoothing", {})
    radius = v.integer(sm, "smoothing", "radius", default=d.smoothing.radius, minimum=0, maximum=limits.MAX_SMOOTHING_RADIUS)
    frames = v.integer(sm, "smoothing", "frames", default=d.smoothing.frames, minimum=1, maximum=limits.MAX_SMOOTHING_FRAMES)
    kernel_name = sm.get("kernel", d.smoothing.kernel.value)
    try:
        kernel = SmoothingKernel(kernel_name)
    except ValueError:
        v.fail("[smoothing].kernel", f"unknown kernel {show_value(kernel_name)} (known: {', '.join(k.value for k in SmoothingKernel)})")
    spread = v.integer(sm, "smoothing", "spread", default=d.smoothing.spread, minimum=1, maximum=limits.MAX_SMOOTHING_SPREAD)
    smoothing = Smoothing(radius, frames, kernel, spread)
    if smoothing.total_weight() * spread >= limits.MAX_SMOOTHING_WEIGHT:
        v.fail("[smoothing]", f"a {kernel.value} window of radius {radius} over {frames} frames (spread {spread}) sums weights to "
                              f"{smoothing.total_weight() * spread}, over the 32-bit limit; use a smaller radius, fewer frames or less spread")

    bits = v.integer(doc.get("atlas", {}), "atlas", "bits", default=d.atlas_bits)
    if bits not in (8, 16):
        v.fail("[atlas].bits", f"must be 8 or 16, got {show_value(bits)}")
    nx, ny, nz = size
    layout = AtlasLayout(nx, ny, nz, bits)
    atlas_bytes = layout.shape[0] * layout.shape[1] * layout.dtype.itemsize
    if atlas_bytes > limits.MAX_ATLAS_BYTES:     # what every viewer accepts in one keyframe
        v.fail("[grid].size", f"{size} at {bits} bits makes a {atlas_bytes}-byte atlas, over the limit of {limits.MAX_ATLAS_BYTES}")

    return Scene(
        size=tuple(size), seed=seed, tick_hz=float(tick_hz), effects=frozenset(effects),
        ellipsoids=tuple(ellipsoids), wind=tuple(float(x) for x in wind), smoothing=smoothing,
        atlas_bits=bits, source=source, **bg,
    )


class _Validator:
    """Small typed accessors that raise SceneError naming source and field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, what: str) -> NoReturn:
        raise SceneError(f"{self.source}: {where}: {what}")

    @staticmethod
    def _name(table: str, key: str) -> str:
        return f"[[{table.split(' #')[0]}]] #{table.split(' #')[1]}.{key}" if " #" in table else f"[{table}].{key}"

    def number(self, t, table, key, default=None, minimum=None, maximum=None, exclusive_min=False):
        if key not in t:
            if default is None:
                self.fail(self._name(table, key), "is required")
            return default
        return self._check_number(t[key], self._name(table, key), minimum, maximum, exclusive_min)

    def _check_number(self, x, where, minimum=None, maximum=None, exclusive_min=False):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            self.fail(where, f"must be a number, got {show_value(x)}")
        # Integers are exact and may be hundreds of digits long: compared as they are, never made floats.
        if isinstance(x, float) and not math.isfinite(x):
            self.fail(where, f"must be finite, got {x!r}")
        if minimum is not None and (x <= minimum if exclusive_min else x < minimum):
            self.fail(where, f"must be {'>' if exclusive_min else '>='} {minimum}, got {show_value(x)}")
        if maximum is not None and x > maximum:
            self.fail(where, f"must be <= {maximum}, got {show_value(x)}")
        return x

    def integer(self, t, table, key, default=None, minimum=None, maximum=None):
        where = self._name(table, key)
        x = t.get(key, default)
        if x is None:
            self.fail(where, "is required")
        if isinstance(x, bool) or not isinstance(x, int):
            self.fail(where, f"must be an integer, got {show_value(x)}")
        return self._check_number(x, where, minimum, maximum)

    def probability(self, t, table, key, default):
        return float(self.number(t, table, key, default=default, minimum=0.0, maximum=1.0))

    def num_list(self, t, table, key, length, minimum=None, exclusive_min=False):
        where = self._name(table, key)
        if key not in t:
            self.fail(where, "is required")
        xs = t[key]
        if not isinstance(xs, list) or (length is not None and len(xs) != length):
            self.fail(where, f"must be a list of {length if length else 'some'} numbers, got {show_value(xs)}")
        return [self._check_number(x, where, minimum, None, exclusive_min) for x in xs]

    def int_list(self, t, table, key, length, minimum=None, default=None):
        where = self._name(table, key)
        xs = t.get(key, default)
        if not isinstance(xs, list) or len(xs) != length or any(isinstance(x, bool) or not isinstance(x, int) for x in xs):
            self.fail(where, f"must be a list of {length} integers, got {show_value(xs)}")
        for x in xs:
            if minimum is not None and x < minimum:
                self.fail(where, f"{show_value(xs)}: every entry must be >= {minimum}")
        return xs


def _clip(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def show_value(x: Any) -> str:
    """A value for an error message, bounded: an integer too long to print is given by its size."""
    if isinstance(x, int) and not isinstance(x, bool) and x.bit_length() > 64:
        return f"an integer of {x.bit_length()} bits"
    if isinstance(x, (list, tuple)):
        return _clip(f"[{', '.join(show_value(y) for y in x[:16])}{', ...' if len(x) > 16 else ''}]")
    if isinstance(x, dict):
        return _clip("{" + ", ".join(f"{show_value(k)}: {show_value(y)}" for k, y in list(x.items())[:16]) + "}")
    return _clip(repr(x))
