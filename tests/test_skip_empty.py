"""Skipping empty slices and bricks (LightSettings.skip_empty) changes nothing that can be seen: the same
lit atlas wherever it reaches an image, the same images, on volumes with empty tiles, none, or only
empty ones, and after tile updates (the occupancy follows the changed tiles)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightSettings, SettingsError
from flatcloud.client.renderer import BRICK, Renderer
from flatcloud.proto.atlas import AtlasLayout

VIEW_TOL = 2e-4         # tests/test_render_gl.py: the quads' vertices move, so fragments may differ in the last bits
SHAPE = (14, 18, 21)    # nz, ny, nx: not multiples of BRICK


def corner_cloud(shape=SHAPE, centre=(4.0, 12.0, 15.0), radius=3.5, seed=1):
    """A noisy ball in one corner: most tiles and bricks empty."""
    rng = np.random.default_rng(seed)
    z, y, x = np.indices(shape)
    r2 = sum((a + 0.5 - c) ** 2 for a, c in zip((z, y, x), centre)) / radius**2
    q = np.where(r2 < 1, rng.integers(1, 256, shape), 0)
    return q.astype(np.uint8)


def volumes():
    full = np.random.default_rng(2).integers(1, 256, SHAPE).astype(np.uint8)
    two = corner_cloud() | corner_cloud(centre=(11.0, 3.0, 4.0), radius=2.5, seed=3)
    return {"corner": corner_cloud(), "two clouds": two, "empty": np.zeros(SHAPE, np.uint8), "full": full}


LIGHTS = [(0.3, 0.2, 0.93), (1, 0, 0), (0, -1, 0), (-1, 1, -1), (0.5, -0.7, 0.2)]
MODES = [dict(mode="forward"), dict(mode="shadows", radius=0), dict(mode="single"), dict(mode="forward", light_scale=0.5, radius=2),
         dict(mode="ms", sky=(0.3, 0.5, 0.8)), dict(mode="ms", sky=(0.3, 0.5, 0.8), phase_g=0.6, sky_directions="axes")]
CAMERAS = [Camera.orbit((10.5, 9, 7), 60, 30, 25), Camera.orbit((10.5, 9, 7), 50, 200, -40),
           Camera.orbit((10.5, 9, 7), 45, 95, 80), Camera(eye=(15.0, 12.0, 4.0), target=(0.0, 0.0, 10.0))]


def renderer(gl, vol):
    nz, ny, nx = vol.shape
    layout = AtlasLayout(nx, ny, nz, 8)
    r = Renderer(layout, gl)
    r.upload_atlas(layout.pack(vol))
    return r


def reaching(vol):
    """Voxels within one voxel (26-neighbourhood) of a non-empty one: where the lit atlas reaches an image."""
    occ = np.pad(vol > 0, 1)
    out = np.zeros_like(occ)
    for dz in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                out |= np.roll(occ, (dz, dy, dx), axis=(0, 1, 2))
    return out[1:-1, 1:-1, 1:-1]


def brick_max(vol):
    nz, ny, nx = vol.shape
    by, bx = -(-ny // BRICK), -(-nx // BRICK)
    out = np.zeros((nz, by, bx), np.float32)
    for j in range(by):
        for i in range(bx):
            out[:, j, i] = vol[:, j * BRICK:(j + 1) * BRICK, i * BRICK:(i + 1) * BRICK].max(axis=(1, 2)) / 255
    return out


def assert_same_light(r, vol, st):
    """The skipping pass's lit (and octave) atlas equals the full pass's wherever it can be seen; alpha everywhere."""
    r.light_pass(replace(st, skip_empty=False))
    full_lit, full_oct = r.lit_volume(), r.octave_volume()
    r.light_pass(st)
    lit, octaves = r.lit_volume(complete=False), r.octave_volume(complete=False)
    seen = reaching(vol)
    np.testing.assert_array_equal(lit[..., 3], full_lit[..., 3])
    np.testing.assert_array_equal(lit[seen], full_lit[seen])
    if st.mode == "ms":
        np.testing.assert_array_equal(octaves[seen], full_oct[seen])
    out = ~r.reach()
    assert seen[~out].any() or not seen.any()
    assert not seen[out].any()                       # the renderer's reach holds every voxel that can be seen
    if st.mode != "ms":     # (the sky pass's columns pass through voxels whose octaves were not gathered)
        assert np.all((lit[out] == 0) | (lit[out] == full_lit[out]))     # elsewhere computed or 0, never stale
    assert np.isfinite(lit).all() and np.isfinite(octaves).all()
    np.testing.assert_array_equal(r.lit_volume(), full_lit)     # complete: the full pass again


def assert_same_images(r, st, slices=(7, 16)):
    for cam in CAMERAS:
        for n in slices:
            want = r.view_pass(cam, (40, 32), n, replace(st, skip_empty=False), background=(0.1, 0.2, 0.3))
            r.lit_valid = st.mode == "unlit"        # the view pass lights again with skipping
            got = r.view_pass(cam, (40, 32), n, st, background=(0.1, 0.2, 0.3))
            np.testing.assert_allclose(got, want, atol=VIEW_TOL * max(1.0, float(want.max())), rtol=0)
            r.lit_valid = False


@pytest.mark.parametrize("light", LIGHTS, ids=str)
@pytest.mark.parametrize("kw", MODES, ids=lambda kw: "-".join(f"{k}={v}" for k, v in kw.items()))
@pytest.mark.parametrize("name", ["corner", "two clouds", "empty", "full"])
def test_skipping_gives_the_same_lit_atlas(gl, light, kw, name):
    vol = volumes()[name]
    r = renderer(gl, vol)
    assert_same_light(r, vol, LightSettings(direction=light, extinction=3.0, **kw))


@pytest.mark.parametrize("kw", MODES + [dict(mode="unlit")], ids=lambda kw: "-".join(f"{k}={v}" for k, v in kw.items()))
@pytest.mark.parametrize("name", ["corner", "two clouds", "empty", "full"])
def test_skipping_gives_the_same_images(gl, kw, name):
    vol = volumes()[name]
    r = renderer(gl, vol)
    assert_same_images(r, LightSettings(direction=(0.4, -0.3, 0.87), extinction=2.5, **kw))


def test_skipping_leaves_out_the_empty_slices(gl):
    st = LightSettings(direction=(0, 0, 1), extinction=3.0)
    r = renderer(gl, corner_cloud())
    r.light_pass(st)
    occupied_tiles = int((r.occupancy.max(axis=(1, 2)) > 0).sum())
    assert 0 < occupied_tiles < SHAPE[0]
    assert r.stats.light_slices == occupied_tiles
    r.light_pass(replace(st, skip_empty=False))
    assert r.stats.light_slices == occupied_tiles + SHAPE[0]
    e = renderer(gl, np.zeros(SHAPE, np.uint8))
    e.light_pass(st)
    assert e.stats.light_slices == 0


def test_occupancy_follows_changed_tiles(gl):
    vol = corner_cloud()
    r = renderer(gl, vol)
    layout = r.layout
    np.testing.assert_array_equal(r.occupancy, brick_max(vol))
    # a new cloud in tiles that were empty, and a tile cleared
    new = vol.copy()
    new[9:12, 2:6, 3:8] = 200
    new[4] = 0
    changed = [4, 9, 10, 11]
    r.update_tiles(layout.pack(new), changed)
    np.testing.assert_array_equal(r.occupancy, brick_max(new))
    st = LightSettings(direction=(0.3, 0.2, 0.93), extinction=3.0)
    assert_same_light(r, new, st)
    assert_same_images(r, st, slices=(14,))


def test_tiles_written_on_the_gpu_update_the_occupancy(gl):
    """GLSmoothing writes the density texture itself and says which tiles changed."""
    vol = corner_cloud()
    r = renderer(gl, vol)
    layout = r.layout
    new = vol.copy()
    new[1:3, 0:5, 0:4] = 120                 # tiles 1, 2: empty before
    new[5] = 0
    pixels = layout.pack(new).astype(np.float32) / layout.max_value
    r.density.write(pixels.astype("f4").tobytes())            # behind the renderer's back, as a compute pass would
    np.testing.assert_array_equal(r.occupancy, brick_max(vol))
    r.lit_valid = True
    r.tiles_changed([1, 2, 5])
    assert not r.lit_valid
    np.testing.assert_array_equal(r.occupancy, brick_max(new))
    st = LightSettings(direction=(-1, 1, -1), extinction=3.0, mode="ms", sky=(0.3, 0.5, 0.8))
    assert_same_light(r, new, st)
    assert_same_images(r, st, slices=(14,))
    with pytest.raises(ValueError, match="outside"):
        r.tiles_changed([SHAPE[0]])


def test_skip_empty_must_be_a_bool():
    with pytest.raises(SettingsError, match="skip_empty"):
        LightSettings(skip_empty="no")


def test_readme_quotes_the_brick_size():
    """README's account of skipping names the brick the renderer uses (a number quoted twice drifts)."""
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert f"(`BRICK`² = {BRICK}×{BRICK} voxels of a tile" in readme
