"""CPU twin of the GL renderer (NumPy, float64): the light pass and the view pass in the
vocabulary of ``kernels/glsl/light_gather.glsl``, ``kernels/glsl/light_draw_slice.glsl`` and
``kernels/glsl/view_pass.glsl``.

The tests hold the GL renderer to these functions; the geometry is defined
once in :mod:`flatcloud.client.lighting` and :mod:`flatcloud.client.camera`.
"""

from __future__ import annotations

import numpy as np

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import PROJECT_BIAS, LightGeometry, LightSettings, major_axis, octave_phases, slice_positions


def opacity(density: np.ndarray, extinction: float, path: float = 1.0) -> np.ndarray:
    """α = 1 − exp(−e·d·path)."""
    return -np.expm1(-extinction * density * path)


def _bilinear_zero(slab: np.ndarray, a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Sample a 2D slice (n1, n2) at continuous voxel coordinates (centres at +½), 0 outside."""
    padded = np.pad(slab, 1)
    x, y = a1 - 0.5 + 1, a2 - 0.5 + 1           # padded index space
    i0, j0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - i0, y - j0
    n1, n2 = padded.shape
    def at(i, j):
        ok = (i >= 0) & (i < n1) & (j >= 0) & (j < n2)
        return np.where(ok, padded[np.clip(i, 0, n1 - 1), np.clip(j, 0, n2 - 1)], 0.0)
    return ((1 - fx) * (1 - fy) * at(i0, j0) + fx * (1 - fy) * at(i0 + 1, j0)
            + (1 - fx) * fy * at(i0, j0 + 1) + fx * fy * at(i0 + 1, j0 + 1))


def light_pass(density: np.ndarray, settings: LightSettings) -> np.ndarray:
    """Lit volume (nz, ny, nx, 4): rgb = light reaching each voxel × colour, a = α per voxel length.

    (In ``unlit`` mode, rgb = 1: what the viewer would show without a light pass.  In ``ms``
    mode rgb is the sky's light a·sky·S; the sun's octaves are :func:`octave_pass`.)
    """
    return light_passes(density, settings)[0]


def octave_pass(density: np.ndarray, settings: LightSettings) -> np.ndarray:
    """The ``ms`` mode's octave volume (nz, ny, nx, 4): O_i = b_ms^i · m^(a_ms^i), m the window's mean T, 0 past N."""
    octaves = light_passes(density, settings)[1]
    if octaves is None:
        raise ValueError(f"the {settings.mode} mode has no octaves (only ms)")
    return octaves


def sky_light(density: np.ndarray, settings: LightSettings) -> np.ndarray:
    """S (nz, ny, nx): Σ_i b_ms^i · Σ_dirs w_dir·exp(−a_ms^i·τ_dir) (kernels/glsl/light_sky.glsl).

    τ_dir = e·(½ d(voxel) + the densities of the voxels beyond it) toward the box edge
    along each axis direction, in the order −x, +x, −y, +y, −z, +z.
    """
    density = np.asarray(density, dtype=np.float64)
    e = settings.extinction
    weights = settings.sky_weights()
    out = np.zeros(density.shape)
    for axis in (0, 1, 2):                            # x, y, z
        dim = 2 - axis                                # its index in (nz, ny, nx)
        inclusive = np.cumsum(density, axis=dim)      # d_0 + .. + d_k
        total = np.take(inclusive, [-1], axis=dim)
        toward_minus = e * (inclusive - 0.5 * density)
        toward_plus = e * (total - inclusive + 0.5 * density)
        for tau, w in ((toward_minus, weights[2 * axis]), (toward_plus, weights[2 * axis + 1])):
            if w == 0:
                continue
            for ka, kb, _ in settings.octave_weights():
                out += w * kb * np.exp(-ka * tau)
    return out


def light_passes(density: np.ndarray, settings: LightSettings) -> tuple[np.ndarray, np.ndarray | None]:
    """(lit volume, octave volume or None): what the GL renderer's two textures hold after its light pass."""
    density = np.asarray(density, dtype=np.float64)
    nz, ny, nx = density.shape
    lit = np.empty((nz, ny, nx, 4))
    lit[..., 3] = opacity(density, settings.extinction)
    if not settings.lit:
        lit[..., :3] = 1.0
        return lit, None
    g = LightGeometry.create(density.shape, settings)
    ms = settings.mode == "ms"
    octaves = np.zeros((nz, ny, nx, 4)) if ms else None
    if octaves is not None:
        lit[..., :3] = settings.albedo * sky_light(density, settings)[..., None] * np.asarray(settings.sky)
        oct_out = np.moveaxis(octaves.transpose(2, 1, 0, 3), g.axis, 0)      # a view into octaves
    vol = np.moveaxis(density.transpose(2, 1, 0), g.axis, 0)          # (n_m, n_a1, n_a2)
    out = np.moveaxis(lit.transpose(2, 1, 0, 3), g.axis, 0)           # a view into lit, same order
    n1, n2 = vol.shape[1:]
    T = np.ones(g.size)
    r = settings.radius
    c = np.asarray(settings.color, dtype=np.float64)
    factor = settings.scale_factor()
    centres1, centres2 = np.arange(n1) + 0.5, np.arange(n2) + 0.5
    w1, w2 = np.arange(g.size[0]), np.arange(g.size[1])
    for s in range(g.count):
        k = g.slice_index(s)
        # ProjectPixel: each voxel centre to its buffer texel
        b1 = np.floor((centres1 + s * g.shift[0] - g.lo[0]) * g.scale + PROJECT_BIAS).astype(int)
        b2 = np.floor((centres2 + s * g.shift[1] - g.lo[1]) * g.scale + PROJECT_BIAS).astype(int)
        if settings.mode == "shadows":
            tau = T[np.ix_(b1, b2)]
        elif ms:
            mean = factor * _window_sum(T, b1, b2, r)
            for i, (ka, kb, _) in enumerate(settings.octave_weights()):
                oct_out[k, :, :, i] = kb * mean ** ka
        else:
            tau = _window_sum(T, b1, b2, r)
        if not ms:
            out[k, :, :, :3] = (tau * factor)[..., None] * c
        # DrawSlice: attenuate the buffer by this slice, seen along the light
        u1 = g.lo[0] + (w1 + 0.5) / g.scale - s * g.shift[0]
        u2 = g.lo[1] + (w2 + 0.5) / g.scale - s * g.shift[1]
        d = _bilinear_zero(vol[k], u1[:, None], u2[None, :])
        T *= 1.0 - opacity(d, settings.extinction, g.path)
    if octaves is not None and settings.isotropic:                     # the sun's octaves with 4π·p = 1 (kernels/glsl/light_sky.glsl)
        lit[..., :3] += settings.albedo * octaves.sum(axis=-1)[..., None] * np.asarray(settings.color)
    return lit, octaves


def _window_sum(T: np.ndarray, b1: np.ndarray, b2: np.ndarray, r: int) -> np.ndarray:
    """Sum of T over the (2r+1)² window around each (b1, b2), texels outside the buffer reading 1."""
    padded = np.pad(T, r + 1, constant_values=1.0)
    padded[0, :] = 0.0
    padded[:, 0] = 0.0
    sat = padded.cumsum(0).cumsum(1)                          # sat[i, j] = sum of padded[:i+1, :j+1]
    lo1, hi1 = b1 + 1 - 1, b1 + 1 + 2 * r                     # padded rows b-r .. b+r, shifted by r+1
    lo2, hi2 = b2 + 1 - 1, b2 + 1 + 2 * r
    return sat[np.ix_(hi1, hi2)] - sat[np.ix_(lo1, hi2)] - sat[np.ix_(hi1, lo2)] + sat[np.ix_(lo1, lo2)]


def combined(lit: np.ndarray, octaves: np.ndarray | None, settings: LightSettings) -> np.ndarray:
    """The light at each voxel with an isotropic phase: ``lit`` itself, in ms mode lit + a·c·Σ O_i."""
    if octaves is None or settings.isotropic:
        return lit
    out = lit.copy()
    out[..., :3] += settings.albedo * octaves.sum(axis=-1)[..., None] * np.asarray(settings.color)
    return out


def _trilinear_clamped(lit: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Sample (nz, ny, nx, C) at points (N, 3) = (x, y, z), voxel centres at +½, clamp to edge."""
    nz, ny, nx = lit.shape[:3]
    q = np.clip(p - 0.5, 0, [nx - 1, ny - 1, nz - 1])
    i0 = np.minimum(np.floor(q).astype(int), [nx - 1, ny - 1, nz - 1])
    f = q - i0
    i1 = np.minimum(i0 + 1, [nx - 1, ny - 1, nz - 1])
    out: np.ndarray | float = 0.0
    for dz in (0, 1):
        z = i1[:, 2] if dz else i0[:, 2]
        wz = f[:, 2] if dz else 1 - f[:, 2]
        for dy in (0, 1):
            y = i1[:, 1] if dy else i0[:, 1]
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dx in (0, 1):
                x = i1[:, 0] if dx else i0[:, 0]
                wx = f[:, 0] if dx else 1 - f[:, 0]
                out = out + (wz * wy * wx)[:, None] * lit[z, y, x]
    assert isinstance(out, np.ndarray)     # the eight corners were added
    return out


def view_pass(volume: np.ndarray, camera: Camera, size: tuple[int, int], slices: int, settings: LightSettings,
              background=(0.0, 0.0, 0.0), octaves: np.ndarray | None = None) -> np.ndarray:
    """Image (H, W, 4) in linear light, row 0 at the top: rgb over ``background``, a = cloud coverage.

    ``volume`` is the lit volume (nz, ny, nx, 4) from :func:`light_pass`, or in
    ``unlit`` mode the density (nz, ny, nx) itself (no light pass: colour 1,
    opacity from the interpolated density).  In ``ms`` mode ``octaves`` is the octave
    volume from :func:`octave_pass` (computed here from nothing else: it is required).
    """
    if settings.mode == "ms" and not settings.isotropic and octaves is None:
        raise ValueError("the ms mode's view pass with a Henyey–Greenstein phase needs the octave volume")
    unlit = settings.mode == "unlit"
    lit = np.asarray(volume, dtype=np.float64)[..., None] if unlit else np.asarray(volume, dtype=np.float64)
    nz, ny, nx = lit.shape[:3]
    n = (nx, ny, nz)
    w, h = size
    eye = np.asarray(camera.eye, dtype=np.float64)
    forward = camera.forward
    m = major_axis(forward)
    others = [a for a in range(3) if a != m]
    rays = camera.rays(w, h).reshape(-1, 3)                           # unit directions, row-major from the top
    depth_per_t = rays @ forward
    spacing = n[m] / slices
    acc = np.zeros((len(rays), 4))
    planes = slice_positions(n[m], slices)
    order = np.argsort(-np.abs(planes - eye[m]), kind="stable")       # back to front
    light = np.asarray(settings.direction)
    phase = 0.75 * (1 + (rays @ light) ** 2) if settings.mode == "single" else None
    ms_phase = settings.mode == "ms" and not settings.isotropic     # isotropic: the sun is in ``volume`` already
    if ms_phase:
        sun = settings.albedo * np.asarray(settings.color)
        phases = np.stack(octave_phases(rays @ light, settings) + [np.zeros(len(rays))] * (4 - settings.octaves), axis=1)
        lit = np.concatenate([lit, np.asarray(octaves, dtype=np.float64)], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p in planes[order]:
            t = (p - eye[m]) / rays[:, m]
            hit = np.isfinite(t) & (t > 0) & (t * depth_per_t >= camera.near) & (t * depth_per_t <= camera.far)
            pos = eye + np.where(hit, t, 0.0)[:, None] * rays
            for a in others:
                hit &= (pos[:, a] >= 0) & (pos[:, a] <= n[a])
            if not hit.any():
                continue
            sample = _trilinear_clamped(lit, pos[hit])
            if unlit:
                rgb, alpha = np.ones((len(sample), 3)), opacity(sample[:, 0], settings.extinction)
            else:
                rgb, alpha = sample[:, :3], sample[:, 3]
            alpha = 1.0 - np.power(np.maximum(1.0 - alpha, 0.0), spacing / np.abs(rays[hit, m]))
            if phase is not None:
                rgb = rgb * phase[hit, None]
            if ms_phase:
                rgb = rgb + np.sum(sample[:, 4:8] * phases[hit], axis=1)[:, None] * sun
            src = np.concatenate([rgb * alpha[:, None], alpha[:, None]], axis=1)
            acc[hit] = src + (1.0 - alpha)[:, None] * acc[hit]
    image = acc.reshape(h, w, 4)
    image[..., :3] += (1.0 - image[..., 3:4]) * np.asarray(background, dtype=np.float64)
    return image
