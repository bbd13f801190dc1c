"""Light and view settings, and the geometry of Algorithm 1 (Domanski 2006) shared by the GL
renderer (``kernels/glsl/light_gather.glsl``, ``kernels/glsl/light_draw_slice.glsl``) and its NumPy twin
(``client/reference/render_twin.py``).

Conventions
-----------
* Volume coordinates: the density volume (nz, ny, nx) fills the box
  [0, nx] × [0, ny] × [0, nz]; voxel (i, j, k) has its centre at
  (i + ½, j + ½, k + ½); z is up.  Axis numbers: 0 = x, 1 = y, 2 = z.
* ``direction`` points *toward* the light (unit length after normalising).
* Opacity of a voxel over a unit path: α = 1 − exp(−e·d), e the extinction
  ("absorption factor") per unit density per voxel length, d in [0, 1].

Algorithm 1, as built here
--------------------------
1. The slice set is the axis m with the largest |l·axis| (ties: z, then y,
   then x).  Slices are the voxel layers along m, processed from the one
   nearest the light: from n_m − 1 down when l_m > 0, from 0 up otherwise.
2. The light buffer holds transmittance T, filled with 1 (the light colour
   c has alpha 1).  It lives in the frame of the first slice: moving one slice
   away from the light, a light ray moves by −l_a/|l_m| along each other axis
   a, so the voxel at a of the s-th slice projects to u = a + s·t_a,
   t_a = l_a/|l_m|.  The buffer spans u in [lo_a, hi_a] = [min(0, (n_m−1)t_a),
   n_a + max(0, (n_m−1)t_a)] at ``light_scale`` texels per voxel.
3. For each slice, each voxel's centre projects to buffer texel
   b = floor((a + ½ + s·t − lo)·scale + 2⁻¹⁰) (ProjectPixel); τ is the sum of T over
   the (2r+1)² window around b, texels outside the buffer reading 1 (no
   cloud there).  ``paper``: I = τ·a·e/(4π²r²), exactly line 9 (undefined at
   r = 0, and (2r+1)²/(πr²) too bright: 2.86 at r = 1).  ``normalised``
   (default): I = a·τ/(2r+1)², the mean transmittance over the texels read,
   defined for r = 0 and never above a ≤ 1.  The voxel's lit colour is c·I.
4. DrawSlice: each buffer texel multiplies T by (1 − α_l), α_l = 1 −
   exp(−e·d·L), with d the slice's density bilinearly sampled (0 outside the
   slice) at a = u − s·t and L = 1/|l_m| the path through one slice along the
   light (hardware blending: ZERO, ONE_MINUS_SRC_ALPHA).

Modes: ``unlit`` (no light pass: colour 1), ``shadows`` (colour c·T at the
voxel's own texel, no gather, no albedo), ``forward`` (Algorithm 1) and
``single`` (Algorithm 1, times the phase 0.75(1 + cos²θ) toward the eye in
the view pass, Harris & Lastra 2001), and ``ms``: light beyond Algorithm 1.

The ``ms`` mode
---------------
The same light buffer and DrawSlice as Algorithm 1 (so the same cost per
slice); what changes is what the gather reads out of it and what the view
pass does with it.

* Multiple scattering (Wrenninge et al. 2013, as in Frostbite and Nubis):
  ``octaves`` N ≤ 4 octaves i = 0..N−1, octave i seeing the extinction
  scaled by a_ms^i, the scattering by b_ms^i and the phase eccentricity by
  c_ms^i.  The light buffer holds T = exp(−τ), so octave i's transmittance
  is T^(a_ms^i) = exp(−a_ms^i·τ); taken of the (2r+1)² window's mean m
  (one power per octave and voxel, not per texel): O_i = b_ms^i · m^(a_ms^i).
  The four O_i are stored in a second RGBA texture (the octave atlas).
* Sky light: the sky (radiance ``sky``, RGB, uniform over the sphere like
  the path tracer's ``constant`` emitter) reaches each voxel along the six
  axis directions (a cheap column march per axis, ``kernels/glsl/light_sky.glsl``);
  the ambient light is S = Σ_i b_ms^i · mean_dirs exp(−a_ms^i·τ_dir), τ_dir
  the optical depth from the voxel centre (half its own voxel) to the box
  edge along each direction (``sky_directions``: ``axes``, all six; ``vertical``,
  up and down only).  The lit atlas's rgb holds a·sky·S, plus a·c·Σ_i O_i
  when the phase is isotropic (the view pass is then the forward mode's).
* View pass: the colour of a sample is a·sky·S + a·c·Σ_i O_i·4π·p_i(θ),
  p_i the dual-lobe Henyey–Greenstein phase (1 − w)·HG(g·c_ms^i) +
  w·HG(g₂·c_ms^i), cos θ = l·ray (``phase_g``, ``phase_g2``, ``phase_mix``;
  all 0: isotropic, 4π·p = 1, folded into the lit atlas by the light pass).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, TypeVar

import numpy as np

from flatcloud.core.errors import BadInput
from flatcloud.proto.messages import DEFAULT_ALBEDO, DEFAULT_EXTINCTION, DEFAULT_LIGHT_DIRECTION

MODES = ("unlit", "shadows", "forward", "single", "ms")
SKY_DIRECTIONS = ("axes", "vertical")
#: The sky's radiance (linear RGB): what the viewers show behind the cloud (``--background``) and, in the
#: ms mode, the light it gets from the sky (``--sky`` defaults to the background).
DEFAULT_SKY = (0.35, 0.55, 0.85)
#: Octaves of the multiple-scattering approximation the octave atlas (RGBA) can hold.
MAX_OCTAVES = 4
NORMALISATIONS = ("normalised", "paper")
#: ProjectPixel adds this many texels before taking the floor, so that projections
#: landing exactly on a texel edge (shifts like 3/8 are exact) fall the same way in
#: the GL renderer's float32 and the reference's float64.
PROJECT_BIAS = 1.0 / 1024.0
#: Axis preference when |l·axis| ties: z, then y, then x.
AXIS_PREFERENCE = (2, 1, 0)


class SettingsError(BadInput):
    """A light or view setting is out of range; the message names it."""


def major_axis(v) -> int:
    """Axis (0 x, 1 y, 2 z) with the largest |component|; ties go to z, then y, then x."""
    mags = [abs(float(c)) for c in v]
    best = max(mags)
    return next(a for a in AXIS_PREFERENCE if mags[a] == best)


@dataclass(frozen=True)
class LightSettings:
    """How a viewer lights the cloud.  Direction, albedo and extinction default to the weather's
    default light (``flatcloud.proto.messages.DEFAULT_*``, also what the server announces in
    ``Welcome.scene.light`` unless its operator sets another); the CLI flags default to these fields."""

    direction: tuple[float, float, float] = DEFAULT_LIGHT_DIRECTION
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    albedo: float = DEFAULT_ALBEDO           # a, scattering coefficient
    extinction: float = DEFAULT_EXTINCTION   # e, per unit density per voxel length
    radius: int = 1               # r, gather half-width in light-buffer texels
    normalisation: str = "normalised"
    mode: str = "forward"
    light_scale: float = 1.0      # light-buffer texels per voxel
    # the ms mode (module docstring); ignored by the other modes
    octaves: int = 3              # N, 1..4 (bench accuracy: a 4th octave adds nothing measurable)
    ms_a: float = 0.75            # a_ms: extinction seen by octave i scaled by a_ms^i, 0 < a_ms <= 1 (bench accuracy: 0.75 beats 0.5)
    ms_b: float = 0.5             # b_ms: scattering of octave i scaled by b_ms^i, 0..1
    ms_c: float = 0.5             # c_ms: phase eccentricity of octave i scaled by c_ms^i, 0..1
    phase_g: float = 0.0          # Henyey–Greenstein eccentricity of the first lobe, -0.95..0.95
    phase_g2: float = 0.0         # of the second lobe
    phase_mix: float = 0.0        # weight of the second lobe, 0..1
    sky: tuple[float, float, float] = DEFAULT_SKY      # sky radiance lighting the cloud, RGB >= 0
    sky_directions: str = "vertical"   # "axes" is a little closer to the path tracer at ~3x the sky pass
    # the GL renderer leaves out empty slices and bricks in both passes (same image, same lit atlas where it reaches the image)
    skip_empty: bool = True

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise SettingsError(f"light direction must be 3 finite numbers, not all 0; got {self.direction}")
        object.__setattr__(self, "direction", tuple(float(x) for x in d / np.linalg.norm(d)))
        if len(self.color) != 3 or not all(math.isfinite(c) and c >= 0 for c in self.color):
            raise SettingsError(f"light colour must be 3 finite numbers >= 0, got {self.color}")
        if self.mode not in MODES:
            raise SettingsError(f"unknown lighting mode {self.mode!r} (known: {', '.join(MODES)})")
        if self.normalisation not in NORMALISATIONS:
            raise SettingsError(f"unknown normalisation {self.normalisation!r} (known: {', '.join(NORMALISATIONS)})")
        if not (math.isfinite(self.extinction) and self.extinction >= 0):
            raise SettingsError(f"extinction e must be finite and >= 0, got {self.extinction}")
        if not (math.isfinite(self.albedo) and self.albedo >= 0):
            raise SettingsError(f"albedo a must be finite and >= 0, got {self.albedo}")
        if self.normalisation == "normalised" and self.albedo > 1:
            raise SettingsError(f"albedo a = {self.albedo} > 1 would add light in the normalised mode; use a <= 1 (or --normalisation paper)")
        if not isinstance(self.radius, int) or self.radius < 0:
            raise SettingsError(f"gather radius r must be an integer >= 0, got {self.radius!r}")
        if self.radius > 64:
            raise SettingsError(f"gather radius r = {self.radius} is over the limit of 64 texels")
        if self.normalisation == "paper" and self.radius == 0 and self.mode in ("forward", "single"):
            raise SettingsError("the paper's normalisation a·e/(4π²r²) is undefined for r = 0; use r >= 1 or --normalisation normalised")
        if not (math.isfinite(self.light_scale) and 0.125 <= self.light_scale <= 8):
            raise SettingsError(f"light-buffer scale must be in 0.125..8 texels per voxel, got {self.light_scale}")
        if not isinstance(self.octaves, int) or not 1 <= self.octaves <= MAX_OCTAVES:
            raise SettingsError(f"octaves N must be an integer in 1..{MAX_OCTAVES}, got {self.octaves!r}")
        if not (math.isfinite(self.ms_a) and 0 < self.ms_a <= 1):
            raise SettingsError(f"octave extinction attenuation a_ms must be in (0, 1], got {self.ms_a}")
        for name in ("ms_b", "ms_c", "phase_mix"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise SettingsError(f"{name} must be in 0..1, got {v}")
        for name in ("phase_g", "phase_g2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and -0.95 <= v <= 0.95):
                raise SettingsError(f"{name} (Henyey–Greenstein eccentricity) must be in -0.95..0.95, got {v}")
        if len(self.sky) != 3 or not all(math.isfinite(c) and c >= 0 for c in self.sky):
            raise SettingsError(f"sky colour must be 3 finite numbers >= 0, got {self.sky}")
        object.__setattr__(self, "sky", tuple(float(c) for c in self.sky))
        if self.sky_directions not in SKY_DIRECTIONS:
            raise SettingsError(f"unknown sky directions {self.sky_directions!r} (known: {', '.join(SKY_DIRECTIONS)})")
        if not isinstance(self.skip_empty, bool):
            raise SettingsError(f"skip_empty must be True or False, got {self.skip_empty!r}")
        if self.mode == "ms" and self.normalisation != "normalised":
            raise SettingsError("the ms mode gathers with the normalised mean; the paper's normalisation is Algorithm 1's (--mode forward)")

    @property
    def lit(self) -> bool:
        return self.mode != "unlit"

    @property
    def isotropic(self) -> bool:
        """The ms mode's phase is isotropic (4π·p = 1): the sun's octaves fold into the lit atlas."""
        return self.phase_g == 0 and (self.phase_g2 == 0 or self.phase_mix == 0)

    def octave_weights(self) -> tuple[tuple[float, float, float], ...]:
        """(extinction scale a_ms^i, scattering scale b_ms^i, eccentricity scale c_ms^i) for each octave."""
        return tuple((self.ms_a ** i, self.ms_b ** i, self.ms_c ** i) for i in range(self.octaves))

    def sky_weights(self) -> tuple[float, float, float, float, float, float]:
        """Weights of the directions −x, +x, −y, +y, −z, +z in the sky light's mean."""
        return (1 / 6,) * 6 if self.sky_directions == "axes" else (0.0, 0.0, 0.0, 0.0, 0.5, 0.5)

    def scale_factor(self) -> float:
        """What multiplies τ (the window's sum of transmittance) into I."""
        if self.mode == "shadows":
            return 1.0
        if self.mode == "ms":
            return 1.0 / (2 * self.radius + 1) ** 2       # octaves hold the mean transmittance; a enters in the view pass
        if self.normalisation == "paper":
            return self.albedo * self.extinction / (4 * math.pi**2 * self.radius**2)
        return self.albedo / (2 * self.radius + 1) ** 2


_T = TypeVar("_T")


def _pair(values: Iterable[_T]) -> tuple[_T, _T]:
    """The two values of a generator over the two axes other than the major one."""
    a, b = values
    return a, b


@dataclass(frozen=True)
class LightGeometry:
    """Where slices project into the light buffer (step 2 above)."""

    axis: int                     # m
    others: tuple[int, int]       # the other two axes, increasing
    first: int                    # index along m of the first slice (nearest the light)
    step: int                     # +1 or -1: index change from one slice to the next
    count: int                    # n_m
    shift: tuple[float, float]    # t_a per slice for the two other axes
    lo: tuple[float, float]       # buffer origin, voxel units
    size: tuple[int, int]         # buffer texels along the two other axes
    scale: float
    path: float                   # L = 1/|l_m|

    @classmethod
    def create(cls, shape_zyx, settings: LightSettings) -> "LightGeometry":
        n = (shape_zyx[2], shape_zyx[1], shape_zyx[0])          # (nx, ny, nz)
        l = settings.direction
        m = major_axis(l)
        others = _pair(a for a in range(3) if a != m)
        shift = _pair(l[a] / abs(l[m]) for a in others)
        span = n[m] - 1
        lo = _pair(min(0.0, span * t) for t in shift)
        hi = _pair(n[a] + max(0.0, span * t) for a, t in zip(others, shift))
        size = _pair(max(1, math.ceil((h - o) * settings.light_scale - 1e-9)) for o, h in zip(lo, hi))
        first, step = (n[m] - 1, -1) if l[m] > 0 else (0, 1)
        return cls(m, others, first, step, n[m], shift, lo, size, settings.light_scale, 1.0 / abs(l[m]))

    def slice_index(self, s: int) -> int:
        return self.first + s * self.step


def hg_4pi(cos_theta, g: float):
    """4π times the Henyey–Greenstein phase: (1 − g²)/(1 + g² − 2g·cos θ)^{3/2} (1 for g = 0)."""
    return (1.0 - g * g) / np.power(1.0 + g * g - 2.0 * g * cos_theta, 1.5)


def octave_phases(cos_theta, settings: LightSettings) -> list:
    """4π·p_i(θ) for each octave: the dual-lobe HG with both eccentricities scaled by c_ms^i."""
    w = settings.phase_mix
    return [(1 - w) * hg_4pi(cos_theta, settings.phase_g * cs) + w * hg_4pi(cos_theta, settings.phase_g2 * cs)
            for _, _, cs in settings.octave_weights()]


def slice_positions(n_m: int, slices: int) -> np.ndarray:
    """Where ``slices`` object-aligned slices cut an axis of ``n_m`` cells: the middle of each of ``slices`` equal parts
    (the renderer and its twin draw the same planes)."""
    return (np.arange(slices) + 0.5) * n_m / slices
