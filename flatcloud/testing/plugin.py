"""The pytest plugin for users' integration tests (registered as ``flatcloud`` through the ``pytest11`` entry point).

Every fixture is named ``flatcloud_…``, so none clashes with a project's own.  Nothing is imported until a fixture
is used: a test session that uses none pays nothing, and one that uses only replays never imports pyopencl.

* ``flatcloud_daemon``: a replay of the built-in recording (no OpenCL), started for the test and stopped after it;
  ``.url``, ``.tokens.viewer`` / ``.tokens.admin``, ``.service`` (the embedding API), ``.wait_for_tick(t)``,
  ``.density_at(points)``.
* ``flatcloud_replay(recording=None, speed=1.0, loop=True, from_tick=None)``: a factory of replays.
* ``flatcloud_live(scene=None, **options)``: a factory of live daemons (OpenCL), e.g. to call
  ``d.run(d.service.density_at(points))`` or ``d.service.set_wind(...)``.
* ``flatcloud_watch`` and ``flatcloud_assert_replica``: :func:`~flatcloud.testing.daemon.watch` and
  :func:`~flatcloud.testing.daemon.assert_replica`.

docs/testing.md has a worked example of a game server's test.
"""

from __future__ import annotations

import pytest


def _started(start):
    """A fixture's factory of daemons (``start(*args, **kwargs)``), every one stopped after the test."""
    started = []

    def make(*args, **kwargs):
        daemon = start(*args, **kwargs)
        started.append(daemon)
        return daemon
    yield make
    for daemon in started:
        daemon.stop()


@pytest.fixture
def flatcloud_replay():
    """Start replays of recordings (``flatcloud_replay(path)``; None: the built-in recording); stopped after the test."""
    from flatcloud.testing.daemon import replay_daemon

    yield from _started(replay_daemon)


@pytest.fixture
def flatcloud_live():
    """Start live daemons of scenes (``flatcloud_live(scene)``; None: the built-in scene; needs OpenCL); stopped after."""
    from flatcloud.testing.daemon import live_daemon

    yield from _started(live_daemon)


@pytest.fixture
def flatcloud_daemon(flatcloud_replay):
    """A replay of the built-in recording, looping, on a free port."""
    return flatcloud_replay()


@pytest.fixture
def flatcloud_watch():
    from flatcloud.testing.daemon import watch

    return watch


@pytest.fixture
def flatcloud_assert_replica():
    from flatcloud.testing.daemon import assert_replica

    return assert_replica
