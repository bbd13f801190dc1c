"""Skipping empty slices and bricks (LightSettings.skip_empty) changes nothing that can be seen: the same
lit atlas wherever it reaches an image, the same images, on volumes with empty tiles, none, or only
empty ones, and after tile updates (the occupancy follows the changed tiles).  The renderer skips only
where it pays (SkipRule): a dense volume takes the whole-slice path and draws what ``skip_empty=False``
draws, bit for bit; the built-in scene still skips; either pass may take either path alone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightSettings, SettingsError
from flatcloud.client.renderer import Renderer
from flatcloud.client.skip import BRICK, SkipRule, light_skip_pays, view_skip_pays
from flatcloud.proto.atlas import AtlasLayout
from helpers import ROOT

VIEW_TOL = 2e-4         # tests/client/test_render_gl.py: the quads' vertices move, so fragments may differ in the last bits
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


def renderer(gl, vol, forced=False):
    """The volume's renderer; ``forced``: skipping on every pass, whether or not it pays (the skipping path itself)."""
    nz, ny, nx = vol.shape
    layout = AtlasLayout(nx, ny, nz, 8)
    r = Renderer(layout, gl)
    r.upload_atlas(layout.pack(vol))
    if forced:
        r.skip_rule = SkipRule(always=True)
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
@pytest.mark.parametrize("name", ["corner", "two clouds", "empty", "full", "full forced"])
def test_skipping_gives_the_same_lit_atlas(gl, light, kw, name):
    vol = volumes()[name.removesuffix(" forced")]
    r = renderer(gl, vol, forced=name.endswith("forced"))
    assert_same_light(r, vol, LightSettings(direction=light, extinction=3.0, **kw))


@pytest.mark.parametrize("kw", MODES + [dict(mode="unlit")], ids=lambda kw: "-".join(f"{k}={v}" for k, v in kw.items()))
@pytest.mark.parametrize("name", ["corner", "two clouds", "empty", "full", "full forced"])
def test_skipping_gives_the_same_images(gl, kw, name):
    vol = volumes()[name.removesuffix(" forced")]
    r = renderer(gl, vol, forced=name.endswith("forced"))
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
    r = renderer(gl, vol, forced=True)
    layout = r.layout
    np.testing.assert_array_equal(r.occupancy, brick_max(vol))
    st = LightSettings(direction=(0.3, 0.2, 0.93), extinction=3.0)
    assert_same_images(r, st, slices=(14,))         # the view's cells counted (and kept) before the change
    # a new cloud in tiles that were empty, and a tile cleared
    new = vol.copy()
    new[9:12, 2:6, 3:8] = 200
    new[4] = 0
    changed = [4, 9, 10, 11]
    r.update_tiles(layout.pack(new), changed)
    np.testing.assert_array_equal(r.occupancy, brick_max(new))
    assert_same_light(r, new, st)
    assert_same_images(r, st, slices=(14,))


def test_tiles_written_on_the_gpu_update_the_occupancy(gl):
    """GLSmoothing writes the density texture itself and says which tiles changed."""
    vol = corner_cloud()
    r = renderer(gl, vol, forced=True)
    layout = r.layout
    st = LightSettings(direction=(-1, 1, -1), extinction=3.0, mode="ms", sky=(0.3, 0.5, 0.8))
    assert_same_images(r, st, slices=(14,))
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
    assert_same_light(r, new, st)
    assert_same_images(r, st, slices=(14,))
    with pytest.raises(ValueError, match="outside"):
        r.tiles_changed([SHAPE[0]])


ADAPTIVE_MODES = [dict(mode="forward"), dict(mode="ms", sky=(0.3, 0.5, 0.8)), dict(mode="unlit")]


def test_the_rule_weighs_the_work_left_out_against_the_quads():
    rule = SkipRule()
    voxels = 64**3
    assert light_skip_pays(0.1, 400, voxels, rule)                       # the built-in scene: a tenth reached, few runs
    assert not light_skip_pays(1.0, 0, voxels, rule)                     # nothing left out: never
    assert not light_skip_pays(0.75, 4246, voxels, rule)                 # measured: past the crossover
    assert light_skip_pays(0.75, 0, voxels, rule)                        # the same share without the quads' cost would pay
    assert light_skip_pays(1.0, 10**6, voxels, SkipRule(always=True))    # forced
    assert view_skip_pays(0.12, 223, 2.7e6, rule)
    assert not view_skip_pays(0.2, 26159, 0.67e6, rule)                  # many small quads on a small image: no
    assert view_skip_pays(0.2, 26159, 9.2e6, rule)                       # the same quads on a large one: yes
    assert not view_skip_pays(1.0, 64, 2.7e6, rule)


@pytest.mark.parametrize("kw", ADAPTIVE_MODES, ids=lambda kw: kw["mode"])
def test_a_dense_volume_takes_the_whole_path_and_draws_the_same(gl, kw):
    r = renderer(gl, volumes()["full"])
    st = LightSettings(direction=(0.4, -0.3, 0.87), extinction=2.5, **kw)
    assert st.skip_empty and (r.occupancy > 0).all()
    for cam in CAMERAS:
        r.lit_valid = False
        want = r.view_pass(cam, (40, 32), 16, replace(st, skip_empty=False), background=(0.1, 0.2, 0.3))
        assert (r.stats.light_path if st.lit else "off", r.stats.view_path) == ("off", "off")
        r.lit_valid = False
        got = r.view_pass(cam, (40, 32), 16, st, background=(0.1, 0.2, 0.3))
        assert r.stats.view_path == "whole"
        assert r.stats.light_path == ("whole" if st.lit else "")     # unlit: no light pass
        np.testing.assert_array_equal(got, want)
    if st.lit:
        full = r.lit_volume(complete=False)
        r.light_pass(replace(st, skip_empty=False))
        np.testing.assert_array_equal(full, r.lit_volume(complete=False))     # the whole pass, nothing left 0


def test_the_whole_light_pass_draws_every_slice(gl):
    r = renderer(gl, volumes()["full"])
    st = LightSettings(direction=(0, 0, 1), extinction=3.0)
    r.light_pass(st)
    assert r.stats.light_path == "whole" and r.stats.light_slices == r.layout.nz
    r.skip_rule = SkipRule(always=True)          # forced: the skipping path, its own geometry, the same count here
    r.light_pass(st)
    assert r.stats.light_path == "skip" and r.stats.light_slices == 2 * r.layout.nz


def test_skip_empty_false_is_the_whole_path_whatever_the_rule(gl):
    r = renderer(gl, corner_cloud())
    r.skip_rule = SkipRule(always=True)
    r.view_pass(CAMERAS[0], (40, 32), 16, LightSettings(extinction=2.5, skip_empty=False))
    assert (r.stats.light_path, r.stats.view_path) == ("off", "off")


def test_the_built_in_scene_still_skips(gl):
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import default_scene

    scene = default_scene()
    pipe = Pipeline(scene)
    pipe.step(40)
    layout = scene.layout
    r = Renderer(layout, gl)
    r.upload_atlas(pipe.atlas())
    assert 0 < (r.occupancy > 0).mean() < 0.3
    size = (layout.nx, layout.ny, layout.nz)
    camera = Camera.orbit(tuple(x / 2 for x in size), 1.6 * sum(x * x for x in size) ** 0.5, -60, 20)
    st = LightSettings(direction=(0.4, 0.3, 0.87), extinction=4.0, radius=1)
    got = r.view_pass(camera, (256, 256), 64, st)
    assert (r.stats.light_path, r.stats.view_path) == ("skip", "skip")
    r.lit_valid = False
    want = r.view_pass(camera, (256, 256), 64, replace(st, skip_empty=False))
    # The same picture but at the volume's silhouette: where the cloud touches the volume's side (x = 64
    # here), a skipping quad's edge along it runs between other vertices than the whole slice's, and a
    # pixel centre on that line may be rasterised by one and not the other (one pixel of 65536 here, on
    # main before the rule too).  Bounded, so that a real difference fails.
    off = np.any(np.abs(got - want) > VIEW_TOL * max(1.0, float(want.max())), axis=2)
    assert off.sum() <= 4, f"{off.sum()} pixels differ"
    np.testing.assert_allclose(got.mean(axis=(0, 1)), want.mean(axis=(0, 1)), atol=1e-5, rtol=0)


@pytest.mark.parametrize("kw", ADAPTIVE_MODES[:2], ids=lambda kw: kw["mode"])
@pytest.mark.parametrize("paths", [("skip", "whole"), ("whole", "skip")], ids="/".join)
def test_either_pass_may_skip_alone(gl, kw, paths):
    """A skipping light pass leaves unreached voxels (0, 0, 0, 0): a whole view pass over them adds nothing;
    a whole light pass under a skipping view pass is the full one."""
    vol = corner_cloud() | corner_cloud(centre=(11.0, 3.0, 4.0), radius=2.5, seed=3)
    r = renderer(gl, vol)
    never, always = 1e30, 0.0
    r.skip_rule = SkipRule(light_quad_voxels=always if paths[0] == "skip" else never,
                           view_quad_fragments=always if paths[1] == "skip" else never)
    st = LightSettings(direction=(0.4, -0.3, 0.87), extinction=2.5, **kw)
    for cam in CAMERAS:
        want = r.view_pass(cam, (40, 32), 14, replace(st, skip_empty=False), background=(0.1, 0.2, 0.3))
        r.lit_valid = False
        got = r.view_pass(cam, (40, 32), 14, st, background=(0.1, 0.2, 0.3))
        assert (r.stats.light_path, r.stats.view_path) == paths
        np.testing.assert_allclose(got, want, atol=VIEW_TOL * max(1.0, float(want.max())), rtol=0)
        r.lit_valid = False


def test_skip_empty_must_be_a_bool():
    with pytest.raises(SettingsError, match="skip_empty"):
        LightSettings(skip_empty="no")


def test_readme_quotes_the_brick_size():
    """docs/viewing.md's account of skipping names the brick the renderer uses (a number quoted twice drifts)."""
    readme = (ROOT / "docs" / "viewing.md").read_text()
    assert f"(`BRICK`² = {BRICK}×{BRICK} voxels of a tile" in readme


def test_the_view_work_is_counted_as_the_quads_would_be_built(gl):
    """The view pass decides from counts (skip.view_work) before building its quads: the same number,
    the same area, on every axis, and the cells those come from are _cells' voxel slices."""
    from flatcloud.client.lighting import slice_positions
    from flatcloud.client import skip

    r = renderer(gl, volumes()["two clouds"])
    n = (SHAPE[2], SHAPE[1], SHAPE[0])
    for m in range(3):
        for slices in (5, n[m], 2 * n[m] + 1):
            planes = slice_positions(n[m], slices)[::-1]
            view = skip.view_cells(r.layout, r.occupancy, planes, m)
            cells, size = skip.cells_along(r.layout, r.occupancy > 0, m)
            k0 = np.clip(np.floor(planes - 0.5).astype(int), 0, n[m] - 1)
            np.testing.assert_array_equal(view[0], skip.dilate(cells[k0] | cells[np.minimum(k0 + 1, n[m] - 1)], axes=(1, 2)))
            assert view[3] == size
            quads, area = skip.view_work(r.layout, view, m)
            _, rects = skip.view_quads(r.layout, planes, m, view)
            assert quads == len(rects) > 0
            assert area == ((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])).sum()


def test_bench_render_sweeps_the_occupancy(tmp_path):
    """`flatcloud bench render --occupancy ... --forced`: clustered volumes with that share of bricks, the
    path the rule took, and the forced skipping timed beside the full and the adaptive passes."""
    import json

    from flatcloud.commands import main

    out = tmp_path / "render.json"
    assert main(["bench", "render", "--sizes", "12", "--resolutions", "16", "--repeats", "1", "--ticks", "1",
                 "--occupancy", "30,100", "--forced", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    by = {(r["volume"], r["mode"]): r for r in rows}
    assert by[("clustered 12³ 30%", "forward")]["occupied_bricks"] == pytest.approx(0.3, abs=0.005)
    assert 0.3 < by[("clustered 12³ 30%", "forward")]["reaching_bricks"] < 1
    assert by[("clustered 12³ 100%", "forward")]["paths"] == ["whole", "whole"]
    assert by[("dense 12³", "ms")]["paths"] == ["whole", "whole"]
    assert all(r["forced_frame_ms"] > 0 and r["skip_frame_ms"] > 0 for r in rows)
