"""Screenshot regressions: tiny synthetic volumes against reference images in tests/client/images/.

Regenerate on purpose (after a deliberate change to the renderer) with

    FLATCLOUD_REGENERATE_IMAGES=1 .venv/bin/python -m pytest tests/client/test_screenshots.py

and commit the new PNGs; the diff shows what changed.  Images are linear
light stored as 16-bit PNG; the tolerance is 2/1000 per channel (drivers
differ in filtering precision).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightSettings
from flatcloud.client.renderer import Renderer
from flatcloud.core.files import read_image, write_image
from flatcloud.proto.atlas import AtlasLayout

IMAGES = Path(__file__).parent / "images"
REGENERATE = os.environ.get("FLATCLOUD_REGENERATE_IMAGES") == "1"
TOLERANCE = 2e-3


def sphere(n=8):
    z, y, x = np.indices((n, n, n)) + 0.5
    r = np.sqrt((x - n / 2) ** 2 + (y - n / 2) ** 2 + (z - n / 2) ** 2)
    return (np.clip(1.0 - r / (n / 2), 0, 1) * 255).astype(np.uint8)


def torus(nx=12, ny=10, nz=6):
    z, y, x = np.indices((nz, ny, nx)) + 0.5
    q = np.sqrt((x - nx / 2) ** 2 + (y - ny / 2) ** 2) - 3.2
    d = np.sqrt(q**2 + (z - nz / 2) ** 2)
    return (np.clip(1.3 - d / 1.6, 0, 1) * 255).astype(np.uint8)


CASES = {
    "sphere_forward": (sphere(), LightSettings(direction=(0.4, 0.3, 0.87), extinction=3.0), Camera.orbit((4, 4, 4), 22, 30, 20)),
    "sphere_shadows_side_light": (sphere(), LightSettings(direction=(-1, 0.1, 0.1), extinction=3.0, mode="shadows"),
                                  Camera.orbit((4, 4, 4), 22, -70, 10)),
    "torus_single_scattering": (torus(), LightSettings(direction=(0.2, -0.5, 0.8), extinction=4.0, mode="single", radius=2),
                                Camera.orbit((6, 5, 3), 30, 120, 45)),
    "torus_unlit_inside": (torus(), LightSettings(mode="unlit", extinction=2.0), Camera((6.0, 5.0, 3.1), (12.0, 8.0, 2.0), fov_y=70)),
    "sphere_paper": (sphere(), LightSettings(direction=(0, 0, 1), extinction=3.0, albedo=1.0, radius=1, normalisation="paper"),
                     Camera.orbit((4, 4, 4), 22, 10, 5)),
    "sphere_ms_from_below": (sphere(), LightSettings(direction=(0.4, 0.3, 0.87), extinction=3.0, mode="ms", sky=(0.3, 0.5, 0.8)),
                             Camera.orbit((4, 4, 4), 22, 30, -40)),
    "torus_ms_dual_lobe_toward_the_sun": (torus(), LightSettings(direction=(0.2, -0.5, 0.8), extinction=4.0, mode="ms", sky=(0.3, 0.5, 0.8),
                                                                  phase_g=0.6, phase_g2=-0.3, phase_mix=0.3, sky_directions="axes"),
                                          Camera.orbit((6, 5, 3), 30, 110, -35)),
}


@pytest.mark.parametrize("name", CASES)
def test_screenshot(gl, name):
    vol, settings, camera = CASES[name]
    nz, ny, nx = vol.shape
    layout = AtlasLayout(nx, ny, nz)
    r = Renderer(layout, gl)
    r.upload_atlas(layout.pack(vol))
    image = r.view_pass(camera, (48, 40), 16, settings, background=(0.3, 0.5, 0.8))
    pixels = (np.clip(image[..., :3], 0, 1) * 65535 + 0.5).astype(np.uint16)   # RGB: PNG alpha would be un-premultiplied
    path = IMAGES / f"{name}.png"
    if REGENERATE:
        IMAGES.mkdir(exist_ok=True)
        write_image(path, pixels)
    assert path.exists(), f"no reference image {path}; regenerate with FLATCLOUD_REGENERATE_IMAGES=1"
    want = read_image(path).astype(np.float64) / 65535
    got = pixels.astype(np.float64) / 65535
    assert want.shape == got.shape
    err = np.abs(got - want).max()
    assert err <= TOLERANCE, f"{name} differs from {path} by up to {err:.4f}"
    assert image[..., 3].max() > 0.2      # a picture of something
