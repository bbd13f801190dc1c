"""The accuracy map's error functions and references are right where the answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flatcloud.bench.accuracy import pareto_front
from flatcloud.client.reference import truth
from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightSettings
from flatcloud.client.renderer import Renderer
from flatcloud.proto.atlas import AtlasLayout
from helpers import blob


def test_rmse_and_psnr():
    a = np.random.default_rng(0).random((5, 6, 3))
    assert truth.rmse(a, a) == 0 and truth.psnr(a, a) == math.inf
    assert truth.rmse(np.zeros((4, 4)), np.full((4, 4), 0.1)) == pytest.approx(0.1)
    assert truth.psnr(np.zeros((4, 4)), np.full((4, 4), 0.1)) == pytest.approx(20.0)
    assert truth.rmse(np.zeros(4), np.array([0, 0, 0, 0.2])) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="shapes differ"):
        truth.rmse(np.zeros(3), np.zeros(4))


def test_pareto_front():
    pts = [(1, 5), (2, 3), (3, 4), (4, 1), (5, 1), (0.5, 9)]
    assert pareto_front(pts) == [5, 0, 1, 3]


def test_transmittance_of_a_uniform_slab_is_beer_lambert():
    d = np.full((6, 4, 4), 0.5)
    st = LightSettings(direction=(0, 0, 1), extinction=2.0)
    T = truth.light_truth(d, st)
    for k in range(6):
        assert T[k, 1, 1] == pytest.approx(math.exp(-2.0 * 0.5 * (6 - (k + 0.5))), rel=1e-9)


@pytest.fixture
def scene_gl(gl):
    d = blob()
    nz, ny, nx = d.shape
    layout = AtlasLayout(nx, ny, nz, 16)
    r = Renderer(layout, gl)
    r.upload_atlas(layout.pack(np.rint(d * 65535).astype(np.uint16)))
    return r, d, Camera.orbit((nx / 2, ny / 2, nz / 2), 30, 35, 25)


def test_gl_raymarch_matches_its_numpy_twin(scene_gl):
    r, d, cam = scene_gl
    st = LightSettings(direction=(0.3, 0.4, 0.86), extinction=1.5)
    for mode in ("forward", "single", "unlit"):
        s = LightSettings(direction=st.direction, extinction=1.5, mode=mode)
        np.testing.assert_allclose(r.raymarch(cam, (40, 30), 24, 8, s, (0.2, 0.3, 0.5)),
                                   truth.raymarch(d, cam, (40, 30), 24, 8, s, (0.2, 0.3, 0.5)), atol=2e-5)


#: Pure absorption (a = 0): no light model at all, so slicing, ray marching and the
#: Beer–Lambert reference must agree; this is the bound, as slices and steps grow.
ABSORPTION_BOUND = 5e-3


def test_pure_absorption_all_three_agree(scene_gl):
    r, d, cam = scene_gl
    st = LightSettings(direction=(0.3, 0.4, 0.86), extinction=1.5, albedo=0.0)
    bg = (0.3, 0.5, 0.8)
    ref = truth.view_truth(d, truth.light_truth(d, st), cam, (48, 36), st, bg, samples_per_voxel=16)
    sliced = r.view_pass(cam, (48, 36), 256, st, bg)
    marched = r.raymarch(cam, (48, 36), 512, 4, st, bg)
    assert not ref[..., :3].any() or ref[..., 3].max() > 0.3          # there is something to absorb
    assert truth.rmse(marched[..., :3], ref[..., :3]) < ABSORPTION_BOUND
    assert truth.rmse(sliced[..., :3], ref[..., :3]) < ABSORPTION_BOUND
    # the error falls as slices are added, down to a floor: the slicer interpolates opacity
    # per voxel, not density, so it converges to within ~3.5e-3 of Beer–Lambert here
    errors = [truth.rmse(r.view_pass(cam, (48, 36), n, st, bg)[..., :3], ref[..., :3]) for n in (4, 16, 64, 256)]
    assert errors[0] > 3 * errors[1] and max(errors[1:]) < ABSORPTION_BOUND


def test_ground_truth_converges_with_its_light_grid():
    d = blob((6, 8, 8))
    st = LightSettings(direction=(0.3, 0.4, 0.86), extinction=2.0)
    cam = Camera.orbit((4, 4, 3), 20, 30, 25)
    images = [truth.view_truth(d, truth.light_truth(d, st, supersample=s), cam, (24, 20), st) for s in (1, 2, 4)]
    fine = truth.raymarch(d, cam, (24, 20), 256, 128, st)
    errs = [truth.rmse(i, fine) for i in images]
    assert errs[2] < errs[1] < errs[0] and errs[2] < 1e-3


def test_path_tracer_conventions_match_the_reference():
    """Where the models coincide the path tracer must agree with the Beer–Lambert reference (needs Mitsuba 3)."""
    from flatcloud.client.reference import pathtrace

    if not pathtrace.available():
        pytest.skip("Mitsuba 3 is not installed (pip install 'flatcloud[pathtrace]')")
    z, y, x = np.indices((8, 10, 12)) + 0.5
    d = np.clip(1.2 - ((x - 4) ** 2 / 9 + (y - 5) ** 2 / 9 + (z - 4) ** 2 / 6), 0, 1)    # off-centre: a mirrored camera would show
    cam = Camera.orbit((6, 5, 4), 30, 35, 25)
    absorb = LightSettings(direction=(0.3, 0.4, 0.86), extinction=1.5, albedo=0.0)
    bg = (0.3, 0.5, 0.8)
    ref = truth.view_truth(d, truth.light_truth(d, absorb), cam, (48, 36), absorb, bg, samples_per_voxel=16)
    assert truth.rmse(pathtrace.render(d, cam, (48, 36), absorb, bg, spp=256), ref[..., :3]) < 6e-3     # noise only
    single = LightSettings(direction=(0.3, 0.4, 0.86), extinction=1.5, albedo=0.9)
    ref = truth.view_truth(d, truth.light_truth(d, single, supersample=3), cam, (48, 36), single)
    pt = pathtrace.render(d, cam, (48, 36), single, spp=256, max_depth=2, sky_light=False)     # single scattering only
    assert truth.rmse(pt, ref[..., :3]) < 8e-3 and pt.mean() == pytest.approx(ref[..., :3].mean(), rel=0.02)

