"""Ground truth for the accuracy map, and the NumPy twin of the ray-marched baseline.

The light model is the one the slicer approximates: Beer–Lambert along the
light (transmittance T = exp(−∫ e·d ds) from a point to the volume's edge
toward the light) and along the view ray (emission c·a·T, extinction e·d),
over a background.  The density field is the trilinear interpolation of the
voxel values (centres at +½), clamped to the edge inside the box
[0, n] and 0 outside it.

* :func:`light_truth` and :func:`view_truth`: float64, a midpoint Beer–Lambert
  march with ``samples_per_voxel`` (≥ 8) samples per voxel length along the
  light (from every voxel centre) and along every view ray; the light reaching
  a view sample is T interpolated trilinearly from the voxel centres.  This
  is the reference for *implementation* error.
* :func:`raymarch`: what ``kernels/glsl/raymarch.glsl`` computes — ``steps``
  samples per view ray between its entry and exit of the box, and at each
  sample a shadow ray of ``shadow_steps`` samples toward the light.
"""

from __future__ import annotations

import numpy as np

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightSettings


def density_at(density: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Trilinear density at points (N, 3) = (x, y, z); clamp to the edge inside the box, 0 outside."""
    nz, ny, nx = density.shape
    n = np.array([nx, ny, nz], float)
    inside = np.all((p >= 0) & (p <= n), axis=1)
    q = np.clip(p - 0.5, 0, n - 1)
    i0 = np.minimum(np.floor(q).astype(int), (n - 1).astype(int))
    f = q - i0
    i1 = np.minimum(i0 + 1, (n - 1).astype(int))
    out = np.zeros(len(p))
    for dz in (0, 1):
        z, wz = (i1[:, 2], f[:, 2]) if dz else (i0[:, 2], 1 - f[:, 2])
        for dy in (0, 1):
            y, wy = (i1[:, 1], f[:, 1]) if dy else (i0[:, 1], 1 - f[:, 1])
            for dx in (0, 1):
                x, wx = (i1[:, 0], f[:, 0]) if dx else (i0[:, 0], 1 - f[:, 0])
                out += wz * wy * wx * density[z, y, x]
    return np.where(inside, out, 0.0)


def box_interval(origins: np.ndarray, dirs: np.ndarray, n) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters (t_enter, t_exit) of the box [0, n]; t_exit < t_enter when missed."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (0.0 - origins) * inv
        t1 = (np.asarray(n, float) - origins) * inv
    lo = np.nanmax(np.where(np.isnan(t0), -np.inf, np.minimum(t0, t1)), axis=1)
    hi = np.nanmin(np.where(np.isnan(t1), np.inf, np.maximum(t0, t1)), axis=1)
    return lo, hi


def optical_depth_to_light(density, points, settings: LightSettings, samples_per_unit: float) -> np.ndarray:
    """∫ e·d along +l from each point to the box edge (midpoint rule)."""
    nz, ny, nx = density.shape
    l = np.asarray(settings.direction, float)
    _, exit_t = box_interval(points, np.broadcast_to(l, points.shape), (nx, ny, nz))
    length = np.maximum(exit_t, 0.0)
    steps = np.maximum(1, np.ceil(length * samples_per_unit)).astype(int)
    h = length / steps
    tau = np.zeros(len(points))
    for i in range(int(steps.max()) if len(steps) else 0):
        active = i < steps
        pts = points[active] + ((i + 0.5) * h[active])[:, None] * l
        tau[active] += settings.extinction * density_at(density, pts) * h[active]
    return tau


def light_truth(density: np.ndarray, settings: LightSettings, samples_per_voxel: int = 8, supersample: int = 1) -> np.ndarray:
    """Transmittance toward the light on a grid ``supersample`` times finer than the voxels
    (cell centres at (i + ½)/s), float64 (s·nz, s·ny, s·nx).  ``supersample=1``: at the voxel centres."""
    if samples_per_voxel < 8:
        raise ValueError("ground truth needs >= 8 samples per voxel")
    density = np.asarray(density, float)
    shape = tuple(supersample * n for n in density.shape)
    z, y, x = np.indices(shape)
    centres = (np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1) + 0.5) / supersample
    return np.exp(-optical_depth_to_light(density, centres, settings, samples_per_voxel)).reshape(shape)


def view_truth(density: np.ndarray, transmittance: np.ndarray, camera: Camera, size, settings: LightSettings,
               background=(0.0, 0.0, 0.0), samples_per_voxel: int = 8) -> np.ndarray:
    """Image (H, W, 4), linear, row 0 at the top: emission c·a·T, extinction e·d, over ``background``."""
    if samples_per_voxel < 8:
        raise ValueError("ground truth needs >= 8 samples per voxel")
    density = np.asarray(density, float)
    nz, ny, nx = density.shape
    scale = transmittance.shape[0] // nz
    w, h = size
    rays = camera.rays(w, h).reshape(-1, 3)
    eye = np.broadcast_to(np.asarray(camera.eye, float), rays.shape)
    t0, t1 = box_interval(eye, rays, (nx, ny, nz))
    t0 = np.maximum(t0, camera.near / np.maximum(rays @ camera.forward, 1e-12))
    length = np.maximum(t1 - t0, 0.0)
    steps = np.where(length > 0, np.maximum(1, np.ceil(length * samples_per_voxel)), 0).astype(int)
    dt = np.where(steps > 0, length / np.maximum(steps, 1), 0.0)
    colour = np.asarray(settings.color, float) * (1.0 if settings.mode == "unlit" else settings.albedo)
    phase = 0.75 * (1 + (rays @ np.asarray(settings.direction)) ** 2) if settings.mode == "single" else np.ones(len(rays))
    acc = np.zeros((len(rays), 3))
    trans = np.ones(len(rays))
    for i in range(int(steps.max()) if len(steps) else 0):
        active = np.flatnonzero(i < steps)
        pts = eye[active] + ((t0[active] + (i + 0.5) * dt[active]))[:, None] * rays[active]
        sigma = settings.extinction * density_at(density, pts)
        light = 1.0 if settings.mode == "unlit" else _transmittance_at(transmittance, pts, scale)
        a = -np.expm1(-sigma * dt[active])
        acc[active] += (trans[active] * a * light * phase[active])[:, None] * colour
        trans[active] *= 1.0 - a
    image = np.concatenate([acc + trans[:, None] * np.asarray(background, float), (1.0 - trans)[:, None]], axis=1)
    return image.reshape(h, w, 4)


def _transmittance_at(transmittance: np.ndarray, pts: np.ndarray, scale: int) -> np.ndarray:
    """Trilinear T (clamp to edge) on its grid of ``scale`` cells per voxel."""
    return density_at(transmittance, np.clip(pts * scale, 0, np.array(transmittance.shape[::-1], float)))


def raymarch(density: np.ndarray, camera: Camera, size, steps: int, shadow_steps: int, settings: LightSettings,
             background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """NumPy twin of kernels/glsl/raymarch.glsl: ``steps`` view samples per ray, ``shadow_steps`` per shadow ray."""
    density = np.asarray(density, float)
    nz, ny, nx = density.shape
    w, h = size
    rays = camera.rays(w, h).reshape(-1, 3)
    eye = np.broadcast_to(np.asarray(camera.eye, float), rays.shape)
    t0, t1 = box_interval(eye, rays, (nx, ny, nz))
    t0 = np.maximum(t0, camera.near / np.maximum(rays @ camera.forward, 1e-12))
    dt = np.maximum(t1 - t0, 0.0) / steps
    l = np.asarray(settings.direction, float)
    colour = np.asarray(settings.color, float) * (1.0 if settings.mode == "unlit" else settings.albedo)
    phase = 0.75 * (1 + (rays @ l) ** 2) if settings.mode == "single" else np.ones(len(rays))
    acc = np.zeros((len(rays), 3))
    trans = np.ones(len(rays))
    hit = dt > 0
    for i in range(steps):
        pts = eye[hit] + (t0[hit] + (i + 0.5) * dt[hit])[:, None] * rays[hit]
        sigma = settings.extinction * density_at(density, pts)
        if settings.mode == "unlit":
            light: float | np.ndarray = 1.0
        else:
            _, exit_t = box_interval(pts, np.broadcast_to(l, pts.shape), (nx, ny, nz))
            ds = np.maximum(exit_t, 0.0) / shadow_steps
            tau = np.zeros(len(pts))
            for j in range(shadow_steps):
                tau += settings.extinction * density_at(density, pts + ((j + 0.5) * ds)[:, None] * l) * ds
            light = np.exp(-tau)
        a = -np.expm1(-sigma * dt[hit])
        acc[hit] += (trans[hit] * a * light * phase[hit])[:, None] * colour
        trans[hit] *= 1.0 - a
    image = np.concatenate([acc + trans[:, None] * np.asarray(background, float), (1.0 - trans)[:, None]], axis=1)
    return image.reshape(h, w, 4)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square error of two linear images (or volumes) of one shape."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} and {b.shape}")
    return float(np.sqrt(np.mean((a - b) ** 2)))


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB for linear images with values up to ``peak``; inf when equal."""
    e = rmse(a, b)
    return float("inf") if e == 0 else 20.0 * np.log10(peak / e)
