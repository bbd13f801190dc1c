"""Shared fixtures: one OpenCL runtime and one GL context for the session.  Helpers are in ``helpers.py``."""

from __future__ import annotations

import os

import pytest

from helpers import make_scene


def pytest_collection_modifyitems(config, items):
    """The device matrix's second leg (``make test-bundled-pocl``: pip's PoCL alone): where that PoCL cannot
    compile on this CPU, only the tests marked ``pip_alone`` run (they check that flatcloud says so in one
    line); the others are skipped with the reason."""
    if os.environ.get("FLATCLOUD_TEST_LEG") != "bundled-pocl":
        return
    from flatcloud.server.sim.opencl import DeviceUnusable, choose_device

    try:
        choose_device()
    except DeviceUnusable as exc:
        reporter = config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.write_line(f"device matrix, pip's PoCL alone: {exc}")
        skip = pytest.mark.skip(reason="pip's PoCL alone cannot compile on this host (the reason is printed above the tests)")
        for item in items:
            if "pip_alone" not in item.keywords:
                item.add_marker(skip)


@pytest.fixture(scope="session")
def gl_context():
    """One headless OpenGL 4.3 context for the session (EGL; Mesa llvmpipe here)."""
    from flatcloud.client.gl_support import create_headless_context

    ctx = create_headless_context()
    yield ctx
    ctx.release()


@pytest.fixture
def gl(gl_context):
    """The GL context, current, failing the test on any GL error it leaves behind.

    Made current for each test: an in-process ``render`` earlier in the run makes
    (and releases) a context of its own, after which GL calls would go elsewhere."""
    with gl_context:
        assert gl_context.error == "GL_NO_ERROR"
        yield gl_context
        err = gl_context.error
    assert err == "GL_NO_ERROR", f"OpenGL error: {err}"


@pytest.fixture(scope="session")
def runtime():
    from flatcloud.server.sim.opencl import default_runtime

    return default_runtime()


@pytest.fixture
def scene_factory():
    return make_scene
