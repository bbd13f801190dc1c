"""Physically based reference: the same density, light and camera path-traced by Mitsuba 3.

Optional (``pip install flatcloud[pathtrace]``): Mitsuba's CPU ``scalar_rgb``
variant, the ``volpath`` integrator and a ``heterogeneous`` medium.  This
measures *model* error: the slicer's light model has single forward
scattering from one directional light and nothing else, while the path
tracer adds multiple scattering, the sky's light on the cloud and an
isotropic phase function.

Conventions, matched to ``client/reference/truth.py``:

* the grid volume's data is the (nz, ny, nx) density, cell-centred, mapped
  onto the box [0, nx] × [0, ny] × [0, nz]; the medium's extinction is
  ``e · density`` per voxel length and its albedo is ``a``;
* the sun is a ``directional`` emitter travelling along −l with irradiance
  4π·c, so that isotropic single scattering σ_s/(4π)·E·T equals the
  slicer's emission a·σ_t·c·T;
* the sky is a ``constant`` emitter of the background colour (seen behind
  the cloud, and lighting it);
* the sensor is a ``perspective`` camera with the same eye, target, up and
  vertical field of view (its film's row 0 is the top row, like ours).

The check that they match is pure absorption (a = 0, no sky light: the
path tracer then only attenuates the background), where the path-traced
image and the Beer–Lambert reference agree to within noise (tested when
Mitsuba is installed).
"""

from __future__ import annotations

import math

import numpy as np

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightSettings


def available() -> bool:
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def render(density: np.ndarray, camera: Camera, size, settings: LightSettings, background=(0.0, 0.0, 0.0),
           spp: int = 64, max_depth: int = 64, sky_light: bool = True, seed: int = 0) -> np.ndarray:
    """Path-traced image (H, W, 3), linear, row 0 at the top."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    T = mi.ScalarTransform4f
    density = np.ascontiguousarray(np.asarray(density, dtype=np.float32))
    nz, ny, nx = density.shape
    w, h = size
    n = np.array([nx, ny, nz], float)
    box = T().translate(mi.ScalarPoint3f(*(n / 2))).scale(mi.ScalarPoint3f(*(n / 2)))
    grid_to_world = T().scale(mi.ScalarPoint3f(*n))
    light = np.asarray(settings.direction, float)
    sun = np.asarray(settings.color, float) * 4 * math.pi
    scene = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": max_depth},
        "sensor": {
            "type": "perspective", "fov": camera.fov_y, "fov_axis": "y", "near_clip": camera.near, "far_clip": camera.far,
            "to_world": T().look_at(origin=mi.ScalarPoint3f(*camera.eye), target=mi.ScalarPoint3f(*camera.target),
                                    up=mi.ScalarPoint3f(*camera.up)),
            "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
        },
        "sun": {"type": "directional", "direction": mi.ScalarVector3f(*(-light)), "irradiance": {"type": "rgb", "value": list(sun)}},
        "cloud": {
            "type": "cube", "to_world": box, "bsdf": {"type": "null"},
            "interior": {
                "type": "heterogeneous", "scale": settings.extinction,
                "albedo": float(settings.albedo),
                "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(density[..., None]), "to_world": grid_to_world,
                            "filter_type": "trilinear", "wrap_mode": "clamp"},
                "phase": {"type": "isotropic"},
            },
        },
    }
    if sky_light or any(background):
        scene["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": list(map(float, background))}}
    return np.array(mi.render(mi.load_dict(scene)), dtype=np.float64)[..., :3]
