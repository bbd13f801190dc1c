"""GL renderer against the CPU reference (float64), and the hard cases of the light model."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from flatcloud.client.reference import render_twin as ref
from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightGeometry, LightSettings, SettingsError, major_axis
from flatcloud.client.renderer import Renderer
from flatcloud.proto.atlas import AtlasLayout

#: GL (float32, hardware bilinear) against float64: stated tolerances.
LIGHT_TOL = 2e-5
VIEW_TOL = 2e-4


def volume(shape_zyx, seed=0, bits=8, kind="random"):
    rng = np.random.default_rng(seed)
    top = (1 << bits) - 1
    if kind == "random":
        q = rng.integers(0, top + 1, shape_zyx)
    elif kind == "blob":
        z, y, x = np.indices(shape_zyx)
        c = [(n - 1) / 2 for n in shape_zyx]
        r2 = sum(((a - ci) / (n / 2.5)) ** 2 for a, ci, n in zip((z, y, x), c, shape_zyx))
        q = np.clip((1.2 - r2) * top, 0, top)
    return q.astype(np.uint8 if bits == 8 else np.uint16)


def setup(gl, vol, bits=8):
    nz, ny, nx = vol.shape
    layout = AtlasLayout(nx, ny, nz, bits)
    r = Renderer(layout, gl)
    r.upload_atlas(layout.pack(vol))
    return r, vol.astype(np.float64) / layout.max_value


LIGHTS = [(0.3, 0.2, 0.93), (0, 0, 1), (0, 0, -1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (1, 1, 1), (-1, 1, -1),
          (0.5, -0.7, 0.2), (1, 1, 0), (0.2, 1, 1), (1, 0.999999, 0.3)]


@pytest.mark.parametrize("light", LIGHTS, ids=str)
@pytest.mark.parametrize("mode", ["forward", "shadows"])
def test_light_pass_matches_reference(gl, light, mode):
    r, d = setup(gl, volume((7, 9, 12), seed=len(str(light))))
    st = LightSettings(direction=light, extinction=2.5, radius=1, mode=mode)
    r.light_pass(st)
    np.testing.assert_allclose(r.lit_volume(), ref.light_pass(d, st), atol=LIGHT_TOL, rtol=0)


@pytest.mark.parametrize("radius, scale, norm", [(0, 1.0, "normalised"), (2, 1.0, "normalised"), (1, 2.0, "normalised"),
                                                 (1, 0.5, "normalised"), (1, 1.0, "paper"), (3, 1.5, "paper"),
                                                 (20, 1.0, "normalised")])
@pytest.mark.parametrize("shape", [(5, 6, 7), (1, 1, 1), (3, 17, 2), (16, 4, 9)])
def test_light_pass_knobs_and_shapes_match_reference(gl, radius, scale, norm, shape):
    r, d = setup(gl, volume(shape, seed=radius))
    st = LightSettings(direction=(0.5, -0.3, 0.8), extinction=3.0, radius=radius, light_scale=scale, normalisation=norm)
    r.light_pass(st)
    np.testing.assert_allclose(r.lit_volume(), ref.light_pass(d, st), atol=LIGHT_TOL, rtol=1e-5)


CAMERAS = [
    Camera.orbit((6, 4.5, 3.5), 25.0, 35.0, 20.0),
    Camera.orbit((6, 4.5, 3.5), 20.0, -120.0, -30.0, fov_y=60),
    Camera.orbit((6, 4.5, 3.5), 30.0, 80.0, 70.0),
    Camera((6.3, 4.1, 3.2), (12.0, 8.0, 0.5)),                 # inside the volume
    Camera((5.9, 4.4, 3.5), (5.9, 9.0, 3.6)),                  # inside, exactly on a y slice (slice at 4.5? see spacing)
]


@pytest.mark.parametrize("cam", range(len(CAMERAS)))
@pytest.mark.parametrize("mode, slices", [("forward", None), ("unlit", 5), ("single", 31), ("shadows", 12)])
def test_view_pass_matches_reference(gl, cam, mode, slices):
    r, d = setup(gl, volume((7, 9, 12), seed=cam, kind="blob"))
    st = LightSettings(extinction=1.5, mode=mode)
    camera = CAMERAS[cam]
    n = (12, 9, 7)[major_axis(camera.forward)]
    slices = slices or n
    img = r.view_pass(camera, (40, 30), slices, st, background=(0.2, 0.3, 0.5))
    vol = ref.light_pass(d, st) if st.lit else d
    want = ref.view_pass(vol, camera, (40, 30), slices, st, background=(0.2, 0.3, 0.5))
    assert np.isfinite(img).all()
    np.testing.assert_allclose(img, want, atol=VIEW_TOL, rtol=0)
    assert want[..., 3].max() > 0.05          # the cloud is in the picture


@pytest.mark.parametrize("cam", range(len(CAMERAS)))
@pytest.mark.parametrize("mode", ["forward", "unlit", "ms"])
def test_view_pass_skipping_empty_bricks_matches_reference(gl, cam, mode):
    """A blob in one corner of a larger volume: most slices and bricks empty, skipped (the default)."""
    vol = np.zeros((14, 13, 20), np.uint8)
    vol[1:8, 3:12, 7:19] = volume((7, 9, 12), seed=cam, kind="blob")
    r, d = setup(gl, vol)
    st = LightSettings(extinction=1.5, mode=mode, **({"sky": SKY} if mode == "ms" else {}))
    assert st.skip_empty and 0 < (r.occupancy > 0).mean() < 0.5
    camera = CAMERAS[cam]
    img = r.view_pass(camera, (40, 30), 13, st, background=(0.2, 0.3, 0.5))
    lit, octaves = ref.light_passes(d, st) if st.lit else (d, None)
    want = ref.view_pass(lit, camera, (40, 30), 13, st, background=(0.2, 0.3, 0.5), octaves=octaves)
    np.testing.assert_allclose(img, want, atol=VIEW_TOL * max(1.0, float(want.max())), rtol=0)


def test_camera_exactly_on_a_slice_plane(gl):
    r, d = setup(gl, volume((8, 8, 8), kind="blob"))
    st = LightSettings(extinction=2.0)
    camera = Camera((4.2, 4.5, 3.9), (4.4, 12.0, 4.1))         # y = 4.5 is a slice plane with 8 slices
    img = r.view_pass(camera, (32, 32), 8, st)
    want = ref.view_pass(ref.light_pass(d, st), camera, (32, 32), 8, st)
    assert np.isfinite(img).all()
    np.testing.assert_allclose(img, want, atol=VIEW_TOL)


def test_uniform_slab_attenuates_as_a_power_of_the_slice_transmittance(gl):
    nz, d0, e = 12, 0.5, 0.7
    r, d = setup(gl, np.full((nz, 6, 6), round(d0 * 255), np.uint8))
    st = LightSettings(direction=(0, 0, 1), extinction=e, radius=0, mode="shadows")
    r.light_pass(st)
    lit = r.lit_volume()
    alpha = 1 - np.exp(-e * round(d0 * 255) / 255)
    for s in range(nz):                               # s slices between the light and layer nz-1-s
        np.testing.assert_allclose(lit[nz - 1 - s, :, :, 0], (1 - alpha) ** s, rtol=1e-5)


def test_empty_volume_lets_the_light_through(gl):
    r, d = setup(gl, np.zeros((5, 6, 7), np.uint8))
    st = LightSettings(direction=(0.2, -0.4, 0.9), color=(1.0, 0.8, 0.6), albedo=0.9)
    r.light_pass(st)
    lit = r.lit_volume()
    np.testing.assert_allclose(lit[..., :3], np.broadcast_to(np.array([0.9, 0.72, 0.54]), lit[..., :3].shape), rtol=1e-6)
    assert not lit[..., 3].any()
    img = r.view_pass(Camera.orbit((3.5, 3, 2.5), 20, 30, 20), (24, 24), 7, st, background=(0.1, 0.2, 0.3))
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(np.array([0.1, 0.2, 0.3], np.float32), img[..., :3].shape))


def test_single_opaque_voxel_casts_its_shadow_down_the_light(gl):
    vol = np.zeros((6, 5, 5), np.uint8)
    vol[4, 2, 2] = 255
    r, _ = setup(gl, vol)
    st = LightSettings(direction=(0, 0, 1), extinction=50.0, radius=0, mode="shadows")
    r.light_pass(st)
    t = r.lit_volume()[..., 0]
    assert np.all(t[:4, 2, 2] < 1e-20)                    # below the voxel: dark
    assert np.all(t[4:, 2, 2] == 1.0)                     # the voxel itself and above: lit
    shadowless = t.copy()
    shadowless[:4, 2, 2] = 1.0
    assert np.all(shadowless == 1.0)                      # nowhere else
    # lit from +x instead, the shadow runs along -x
    r.light_pass(LightSettings(direction=(1, 0, 0), extinction=50.0, radius=0, mode="shadows"))
    t = r.lit_volume()[..., 0]
    assert np.all(t[4, 2, :2] < 1e-20) and np.all(t[4, 2, 2:] == 1.0) and t[3, 2, 1] == 1.0


HARD = {
    "r=0": dict(radius=0),
    "r larger than a tile": dict(radius=40),
    "light along an axis": dict(direction=(0, 0, -1)),
    "light on the diagonal": dict(direction=(-1, 1, 1)),
    "light at the slice-set switch": dict(direction=(1, 1 - 1e-7, 0.2)),
    "fully opaque": dict(extinction=1e4),
    "a=0": dict(albedo=0.0),
    "e=0": dict(extinction=0.0),
    "large a*e (paper)": dict(albedo=50.0, extinction=500.0, normalisation="paper"),
}


@pytest.mark.parametrize("case", HARD, ids=list(HARD))
@pytest.mark.parametrize("bits, shape", [(8, (6, 7, 9)), (16, (6, 7, 9)), (8, (1, 1, 1)), (16, (2, 13, 3))])
def test_hard_cases_stay_finite_and_bounded(gl, case, bits, shape):
    vol = volume(shape, seed=3, bits=bits)
    if case == "fully opaque":
        vol[:] = (1 << bits) - 1
    r, d = setup(gl, vol, bits)
    st = LightSettings(**{"direction": (0.3, 0.4, 0.86), "extinction": 3.0, **HARD[case]})
    r.light_pass(st)
    lit = r.lit_volume()
    assert np.isfinite(lit).all()
    assert (lit >= 0).all() and (lit[..., 3] <= 1).all()
    if st.normalisation == "normalised":
        assert (lit[..., :3] <= np.asarray(st.color) * (1 + 1e-6)).all()
    # float32 products of many strong attenuations drift ~1e-3 relative; a*e = 25000 scales that up
    np.testing.assert_allclose(lit, ref.light_pass(d, st), atol=LIGHT_TOL * max(1.0, st.scale_factor()), rtol=5e-3)
    for camera in (CAMERAS[0], Camera((d.shape[2] / 2 + 0.1, d.shape[1] / 2 + 0.2, d.shape[0] / 2), (40.0, 30.0, 1.0))):
        img = r.view_pass(camera, (16, 12), 9, st)
        assert np.isfinite(img).all() and (img >= 0).all()


def test_paper_normalisation_over_brightens_as_the_design_says():
    # a=e=1, r=1, no cloud: paper gives (2r+1)^2/(4 pi^2 r^2) = 9/(4 pi^2); normalised gives 1
    d = np.zeros((3, 4, 4))
    paper = ref.light_pass(d, LightSettings(albedo=1.0, extinction=1.0, radius=1, normalisation="paper"))
    norm = ref.light_pass(d, LightSettings(albedo=1.0, extinction=1.0, radius=1))
    assert paper[..., 0].max() == pytest.approx(9 / (4 * np.pi**2))
    assert norm[..., 0].max() == pytest.approx(1.0)
    assert 9 / (np.pi * 1) == pytest.approx(2.86, abs=0.01)    # the (2r+1)^2/(pi r^2) of DESIGN.md


def test_ties_between_axes_are_broken_deterministically():
    assert major_axis((1, 1, 1)) == 2 and major_axis((-1, 1, 0.5)) == 1 and major_axis((1, -1, 1)) == 2
    assert major_axis((0.2, 0.3, 0.1)) == 1 and major_axis((-5, 1, 1)) == 0
    g = LightGeometry.create((4, 5, 6), LightSettings(direction=(1, 1, 1)))
    assert g.axis == 2 and g.first == 3 and g.step == -1


def test_settings_refuse_bad_values():
    for kw, what in [(dict(direction=(0, 0, 0)), "not all 0"), (dict(mode="glow"), "unknown lighting mode"),
                     (dict(radius=-1), "integer >= 0"), (dict(radius=0, normalisation="paper"), "undefined for r = 0"),
                     (dict(albedo=1.5), "> 1 would add light"), (dict(extinction=-1.0), ">= 0"),
                     (dict(light_scale=0.0), "0.125..8"), (dict(direction=(np.nan, 0, 1)), "finite")]:
        with pytest.raises(SettingsError, match=what):
            LightSettings(**kw)


def test_no_light_pass_when_unlit(gl):
    r, d = setup(gl, volume((4, 5, 6)))
    r.view_pass(CAMERAS[0], (16, 16), 4, LightSettings(mode="unlit"))
    assert r.stats.light_passes == 0 and r.stats.view_passes == 1
    with pytest.raises(ValueError, match="no light pass"):
        r.light_pass(LightSettings(mode="unlit"))


def test_changed_tiles_only_are_uploaded_and_give_the_full_upload(gl):
    vol = volume((9, 5, 6), seed=1)
    layout = AtlasLayout(6, 5, 9)
    a, b = Renderer(layout, gl), Renderer(layout, gl)
    a.upload_atlas(layout.pack(vol))
    changed = vol.copy()
    changed[[2, 7]] = 255 - changed[[2, 7]]
    a.update_tiles(layout.pack(changed), [2, 7])
    b.upload_atlas(layout.pack(changed))
    assert a.stats.tile_uploads == 2 and a.stats.uploads == 1
    assert a.density.read() == b.density.read()


def test_flat_texture_sampling_does_not_bleed_between_tiles(gl):
    # neighbouring tiles hold 0 and 255 side by side in the atlas; a view straight along x sees their edges
    vol = np.zeros((4, 6, 6), np.uint8)
    vol[1] = 255
    vol[2, :, 0] = 255
    r, d = setup(gl, vol)
    st = LightSettings(mode="unlit", extinction=3.0)
    camera = Camera((-20.0, 3.05, 2.13), (10.0, 3.01, 2.07), fov_y=21)   # generic: no quad edge on a pixel centre
    img = r.view_pass(camera, (48, 32), 6, st)
    np.testing.assert_allclose(img, ref.view_pass(d, camera, (48, 32), 6, st), atol=VIEW_TOL)


# -- the ms mode: octaves, sky light, Henyey–Greenstein phase ------------------------------

SKY = (0.35, 0.55, 0.85)
MS = [dict(), dict(octaves=1), dict(octaves=3, ms_a=0.5, ms_b=0.6), dict(sky_directions="axes"), dict(radius=0, light_scale=2.0),
      dict(phase_g=0.6, phase_g2=-0.3, phase_mix=0.3, ms_c=0.5), dict(sky=(0.0, 0.0, 0.0), radius=2)]


@pytest.mark.parametrize("light", LIGHTS[:8], ids=str)
@pytest.mark.parametrize("kw", range(len(MS)))
def test_ms_light_pass_matches_reference(gl, light, kw):
    r, d = setup(gl, volume((7, 9, 12), seed=kw))
    st = LightSettings(**{"direction": light, "extinction": 2.5, "mode": "ms", "sky": SKY, "color": (1.0, 0.9, 0.8), **MS[kw]})
    r.light_pass(st)
    lit, octaves = ref.light_passes(d, st)
    np.testing.assert_allclose(r.lit_volume(), lit, atol=LIGHT_TOL, rtol=1e-5)
    np.testing.assert_allclose(r.octave_volume(), octaves, atol=LIGHT_TOL, rtol=1e-5)
    assert not octaves[..., st.octaves:].any()


@pytest.mark.parametrize("cam", range(len(CAMERAS)))
@pytest.mark.parametrize("kw", [0, 3, 5])
def test_ms_view_pass_matches_reference(gl, cam, kw):
    r, d = setup(gl, volume((7, 9, 12), seed=cam, kind="blob"))
    st = LightSettings(**{"extinction": 1.5, "mode": "ms", "sky": SKY, **MS[kw]})
    camera = CAMERAS[cam]
    n = (12, 9, 7)[major_axis(camera.forward)]
    img = r.view_pass(camera, (40, 30), n, st, background=SKY)
    lit, octaves = ref.light_passes(d, st)
    want = ref.view_pass(lit, camera, (40, 30), n, st, background=SKY, octaves=octaves)
    assert np.isfinite(img).all()
    np.testing.assert_allclose(img, want, atol=VIEW_TOL * max(1.0, float(want.max())), rtol=0)
    assert want[..., 3].max() > 0.05


def test_ms_empty_volume_gets_every_octave_and_the_whole_sky():
    d = np.zeros((4, 5, 6))
    st = LightSettings(mode="ms", albedo=0.8, color=(1.0, 0.5, 0.25), sky=(0.2, 0.4, 0.6), octaves=3, ms_b=0.5)
    lit, octaves = ref.light_passes(d, st)
    np.testing.assert_allclose(octaves[..., :3], np.broadcast_to([1.0, 0.5, 0.25], (4, 5, 6, 3)))
    total = 1 + 0.5 + 0.25                                   # sum of b^i over the octaves, nothing in the way
    np.testing.assert_allclose(lit[..., :3], np.broadcast_to(0.8 * total * (np.array([0.2, 0.4, 0.6]) + [1.0, 0.5, 0.25]), (4, 5, 6, 3)))


def test_ms_sky_light_of_a_uniform_slab_is_beer_lambert_up_and_down():
    nz, d0, e = 6, 0.5, 0.8
    st = LightSettings(mode="ms", extinction=e, octaves=2, ms_a=0.5, ms_b=0.5, sky_directions="vertical")
    S = ref.sky_light(np.full((nz, 3, 3), d0), st)
    for k in range(nz):
        up, down = e * d0 * (nz - k - 0.5), e * d0 * (k + 0.5)
        want = sum(b * 0.5 * (np.exp(-a * up) + np.exp(-a * down)) for a, b in ((1, 1), (0.5, 0.5)))
        assert S[k, 1, 1] == pytest.approx(want, rel=1e-12)


def test_ms_with_one_octave_and_no_sky_is_the_forward_mode():
    d = volume((6, 7, 8), seed=5).astype(np.float64) / 255
    st = LightSettings(direction=(0.3, -0.2, 0.9), extinction=2.0, radius=1)
    lit = ref.light_pass(d, st)
    ms = ref.light_pass(d, LightSettings(direction=st.direction, extinction=2.0, radius=1, mode="ms", octaves=1, sky=(0.0, 0.0, 0.0)))
    np.testing.assert_allclose(ms, lit, rtol=1e-12, atol=0)


def test_hg_phase_is_normalised_and_dual_lobe_mixes():
    from flatcloud.client.lighting import hg_4pi, octave_phases

    mu = np.linspace(-1, 1, 200001)
    for g in (-0.8, 0.0, 0.3, 0.95):
        assert np.trapezoid(hg_4pi(mu, g), mu) / 2 == pytest.approx(1.0, rel=1e-4)   # ∫ p dω = 1
    st = LightSettings(mode="ms", phase_g=0.6, phase_g2=-0.3, phase_mix=0.25, ms_c=0.5, octaves=2)
    p0, p1 = octave_phases(np.array([1.0]), st)
    assert p0[0] == pytest.approx(0.75 * hg_4pi(1.0, 0.6) + 0.25 * hg_4pi(1.0, -0.3))
    assert p1[0] == pytest.approx(0.75 * hg_4pi(1.0, 0.3) + 0.25 * hg_4pi(1.0, -0.15))


MS_HARD = {
    "albedo 1, octaves that do not fade": dict(albedo=1.0, ms_a=1.0, ms_b=1.0, octaves=4),
    "huge a*e": dict(albedo=1.0, extinction=1e4),
    "fully opaque": dict(extinction=1e4),
    "empty": dict(),
    "grazing light": dict(direction=(1.0, 1e-7, 1e-4)),
    "strong forward phase": dict(phase_g=0.95, phase_g2=-0.95, phase_mix=0.5, ms_c=1.0),
    "e=0": dict(extinction=0.0),
}


@pytest.mark.parametrize("case", MS_HARD, ids=list(MS_HARD))
@pytest.mark.parametrize("bits, shape", [(8, (6, 7, 9)), (16, (2, 13, 3)), (8, (1, 1, 1))])
def test_ms_hard_cases_stay_finite_and_bounded(gl, case, bits, shape):
    vol = volume(shape, seed=3, bits=bits)
    if case == "fully opaque":
        vol[:] = (1 << bits) - 1
    if case == "empty":
        vol[:] = 0
    r, d = setup(gl, vol, bits)
    st = LightSettings(**{"direction": (0.3, 0.4, 0.86), "extinction": 3.0, "mode": "ms", "sky": SKY, **MS_HARD[case]})
    r.light_pass(st)
    lit, octaves = r.lit_volume(), r.octave_volume()
    assert np.isfinite(lit).all() and np.isfinite(octaves).all()
    assert (lit >= 0).all() and (lit[..., 3] <= 1).all() and (octaves >= 0).all()
    b_sum = sum(b for _, b, _ in st.octave_weights())
    assert (octaves <= np.array([b for _, b, _ in st.octave_weights()] + [0] * (4 - st.octaves)) * (1 + 1e-6)).all()
    bound = st.albedo * b_sum * (np.asarray(st.sky) + np.asarray(st.color))
    assert (lit[..., :3] <= bound * (1 + 1e-6)).all()
    want_lit, want_oct = ref.light_passes(d, st)
    np.testing.assert_allclose(lit, want_lit, atol=LIGHT_TOL * max(1.0, b_sum), rtol=5e-3)
    np.testing.assert_allclose(octaves, want_oct, atol=LIGHT_TOL, rtol=5e-3)
    peak = max(max(hg_max(st.phase_g * c), hg_max(st.phase_g2 * c)) for _, _, c in st.octave_weights())
    inside = Camera((d.shape[2] / 2 + 0.1, d.shape[1] / 2 + 0.2, d.shape[0] / 2), (40.0, 30.0, 1.0))
    for camera in (CAMERAS[0], inside):
        img = r.view_pass(camera, (16, 12), 9, st, background=SKY)
        assert np.isfinite(img).all() and (img >= 0).all()
        assert (img[..., :3] <= np.maximum(bound.max() * peak, max(SKY)) * (1 + 1e-5)).all()


def hg_max(g: float) -> float:
    """The largest 4π·p of a Henyey–Greenstein lobe: (1 + |g|)/(1 − |g|)²."""
    return (1 + abs(g)) / (1 - abs(g)) ** 2


def test_ms_settings_refuse_bad_values():
    for kw, what in [(dict(octaves=0), "octaves N"), (dict(octaves=5), "octaves N"), (dict(ms_a=0.0), r"\(0, 1\]"),
                     (dict(ms_b=1.5), "ms_b must be in 0..1"), (dict(ms_c=-0.1), "ms_c"), (dict(phase_g=0.99), "-0.95..0.95"),
                     (dict(phase_mix=2.0), "phase_mix"), (dict(sky=(0.0, -1.0, 0.0)), "sky colour"),
                     (dict(sky_directions="diagonal"), "unknown sky directions"), (dict(normalisation="paper"), "normalised mean"),
                     (dict(ms_b=float("nan")), "ms_b")]:
        with pytest.raises(SettingsError, match=what):
            LightSettings(mode="ms", **kw)


def test_render_command_in_the_ms_mode_lights_with_the_sky(tmp_path):
    from flatcloud.commands import main
    from flatcloud.core.files import read_image

    scene = tmp_path / "scene.toml"
    scene.write_text("[grid]\nsize = [24, 20, 10]\n[sim]\nseed = 2\n[[ellipsoids]]\ncenter = [12, 10, 4]\nradii = [8, 7, 3]\n"
                     "p_ext = 0.001\np_hum = 0.3\np_act = 0.02\n")
    state = tmp_path / "state.npz"
    assert main(["sim", str(scene), "--ticks", "30", "--out", str(state)]) == 0
    out, lit = tmp_path / "below.png", tmp_path / "lit.npz"
    args = ["render", str(state), "--out", str(out), "--size", "40x30", "--mode", "ms", "--camera", "orbit:30,-40",
            "--phase-g", "0.4", "--octaves", "2", "--background", "0.3,0.5,0.8", "--lit-out", str(lit)]
    # its own process: a render in this one would make its EGL context current under the session's
    proc = subprocess.run([sys.executable, "-m", "flatcloud", *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert read_image(out).shape == (30, 40, 3)
    st = LightSettings(mode="ms", phase_g=0.4, octaves=2, sky=(0.3, 0.5, 0.8))
    with np.load(state) as s:
        d = AtlasLayout(24, 20, 10).unpack(s["atlas"]) / 255.0
    assert d.max() > 0.3                      # there is a cloud
    with np.load(lit) as f:
        np.testing.assert_allclose(f["lit"], ref.combined(*ref.light_passes(d, st), st), atol=LIGHT_TOL, rtol=1e-5)
    assert main(args[:-2] + ["--sky", "0,0,-1"]) == 2                      # refused before any GL


def test_light_flags_not_given_take_the_servers_welcome_light():
    from flatcloud.commands import build_parser
    from flatcloud.commands.render import settings_from
    from flatcloud.proto.messages import Light

    served = Light((0.0, 0.6, 0.8), 0.5, 7.0)
    args = build_parser().parse_args(["render", "ws://127.0.0.1:1", "--out", "x.png"])
    st = settings_from(args, served)
    assert st.direction == pytest.approx((0.0, 0.6, 0.8), abs=1e-6) and st.albedo == 0.5 and st.extinction == 7.0
    assert settings_from(args) == LightSettings(sky=st.sky)                 # no Welcome: the defaults
    args = build_parser().parse_args(["render", "ws://127.0.0.1:1", "--out", "x.png", "--albedo", "0.25", "--light", "1,0,0"])
    st = settings_from(args, served)
    assert st.albedo == 0.25 and st.direction == (1.0, 0.0, 0.0) and st.extinction == 7.0   # a flag given wins


#: The ms model's error against the path tracer on the small blob below (multiple scattering and the
#: sky's light in both): the issue's goal.  Measured with Mitsuba 3.9.1: forward 0.186, ms 0.043, of which
#: ~0.022 is the path tracer's own noise at 128 spp (two seeds differ by 0.031).
MS_MODEL_BOUND = 0.08


def test_ms_model_is_closer_to_the_path_tracer_than_algorithm_1(gl):
    """Model error (needs Mitsuba 3): the ms light model against volpath, Algorithm 1 beside it."""
    from flatcloud.client.reference import pathtrace
    from flatcloud.client.reference.truth import rmse

    if not pathtrace.available():
        pytest.skip("Mitsuba 3 is not installed (pip install 'flatcloud[pathtrace]')")
    from helpers import blob

    d = blob()
    nz, ny, nx = d.shape
    layout = AtlasLayout(nx, ny, nz, 16)
    r = Renderer(layout, gl)
    r.upload_atlas(layout.pack(np.rint(d * 65535).astype(np.uint16)))
    cam = Camera.orbit((nx / 2, ny / 2, nz / 2), 30, 35, 25)
    bg = (0.35, 0.55, 0.85)
    forward = LightSettings(direction=(0.4, 0.3, 0.87), extinction=4.0, albedo=0.9)
    ms = LightSettings(direction=forward.direction, extinction=4.0, albedo=0.9, mode="ms", sky=bg)
    pt = pathtrace.render(d, cam, (48, 36), forward, bg, spp=128)
    errors = {}
    for st in (forward, ms):
        r.light_pass(st)
        errors[st.mode] = rmse(r.view_pass(cam, (48, 36), 12, st, bg)[..., :3], pt)
    assert errors["ms"] < MS_MODEL_BOUND < errors["forward"] and errors["ms"] < errors["forward"] / 2, errors
