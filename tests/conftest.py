"""Shared fixtures: one OpenCL runtime for the session, small scenes built in code."""

from __future__ import annotations

import numpy as np
import pytest

from flatcloud.server.scene import Ellipsoid, Scene, Smoothing, SmoothingKernel, Effect
from flatcloud.server.state import CloudState


@pytest.fixture(scope="session")
def gl_context():
    """One headless OpenGL 4.3 context for the session (EGL; Mesa llvmpipe here)."""
    from flatcloud.client.renderer import create_headless_context

    ctx = create_headless_context()
    yield ctx
    ctx.release()


@pytest.fixture
def gl(gl_context):
    """The GL context, failing the test on any GL error it leaves behind."""
    assert gl_context.error == "GL_NO_ERROR"
    yield gl_context
    err = gl_context.error
    assert err == "GL_NO_ERROR", f"OpenGL error: {err}"


@pytest.fixture(scope="session")
def runtime():
    from flatcloud.server.opencl import default_runtime

    return default_runtime()


def make_scene(size=(37, 19, 5), effects=tuple(Effect), wind=(0.0, 1.0, -0.5, 2.25), radius=1, frames=2,
               kernel="box", spread=1, bits=8, seed=11, p_ext=0.05, p_hum=0.02, p_act=0.005, ellipsoids=None) -> Scene:
    """A scene exercising every rule on a small, odd-sized grid."""
    nx, ny, nz = size
    if ellipsoids is None:
        ellipsoids = (Ellipsoid(center=((nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 3), radii=(nx / 3, ny / 3, max(nz / 2, 1)),
                                p_ext=p_ext / 10, p_hum=min(1.0, p_hum * 10), p_act=min(1.0, p_act * 20)),)
    return Scene(size=size, seed=seed, effects=frozenset(Effect(e) for e in effects), p_ext=p_ext, p_hum=p_hum,
                 p_act=p_act, ellipsoids=ellipsoids, wind=tuple(wind[: nz]), smoothing=Smoothing(radius, frames, SmoothingKernel(kernel), spread),
                 atlas_bits=bits, source="<test>")


def random_state(shape, seed=0, density=(0.4, 0.1, 0.2), tick=0) -> CloudState:
    rng = np.random.default_rng(seed)
    return CloudState(*(rng.random(shape) < d for d in density), tick=tick)


@pytest.fixture
def scene_factory():
    return make_scene
