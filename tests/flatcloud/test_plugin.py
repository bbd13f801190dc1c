"""The pytest plugin (flatcloud/testing): the worked example of docs/testing.md runs with OpenCL hidden and pyopencl
never imported; the built-in recording it replays is the built-in scene's weather, tick for tick."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np

from flatcloud.server.sim.scene import default_scene
from flatcloud.testing import plugin
from flatcloud.testing.daemon import builtin_recording, replay_daemon, watch
from helpers import NO_PYOPENCL, ROOT, offline_atlases

RUN_EXAMPLE = NO_PYOPENCL + r"""
import pytest
code = pytest.main(["docs/examples/test_game_server.py", "-q", "-p", "no:cacheprovider"])
print("pyopencl imported:", "pyopencl" in sys.modules)
sys.exit(code)
"""


def test_the_worked_example_runs_without_opencl(tmp_path):
    empty = tmp_path / "no-icds"
    empty.mkdir()
    out = subprocess.run([sys.executable, "-c", RUN_EXAMPLE], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OCL_ICD_VENDORS": str(empty)})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "3 passed" in out.stdout and "pyopencl imported: False" in out.stdout


def test_every_fixture_is_named_flatcloud():
    fixtures = [name for name in dir(plugin) if hasattr(getattr(plugin, name), "_pytestfixturefunction")
                or type(getattr(plugin, name)).__name__ == "FixtureFunctionDefinition"]
    assert fixtures and all(name.startswith("flatcloud_") for name in fixtures), fixtures


def test_the_builtin_recording_is_the_builtin_scenes_weather():
    """Regenerate with ``python -m flatcloud.testing.make_recording`` when the simulation changes."""
    truth = offline_atlases(default_scene(), 200)
    with replay_daemon(builtin_recording(), speed=20.0, loop=False) as daemon:
        for codec in ("cells", "atlas"):
            seen = watch(daemon.url, until=200, codec=codec, token=daemon.tokens.viewer)
            assert seen.updates and all(u.hash_ok for u in seen.updates)
            assert np.array_equal(seen.replica.atlas, truth[seen.tick]), f"{codec}: tick {seen.tick} is not the built-in scene's"


def test_a_replay_daemon_answers_density_at_and_gives_its_port_back():
    import socket

    from flatcloud.proto.messages import ReplayAction

    async def pause(service):
        return service.control(ReplayAction.PAUSE, 0)

    with replay_daemon(speed=4.0) as daemon:
        daemon.wait_for_tick(40)
        daemon.run(pause(daemon.service))
        time.sleep(0.3)                                  # the tick being read when it came still goes out
        at = daemon.tick
        layout = daemon.service.feeder.layout
        volume = layout.unpack(daemon.atlas_at(at)) / layout.max_value
        cells = [(32, 32, 10), (0, 0, 0), (40, 30, 12), (33, 31, 9)]
        got = daemon.density_at(cells)
        assert daemon.tick == at and np.allclose(got, [volume[z, y, x] for x, y, z in cells])
        assert got.max() > 0                             # some cloud at the source by tick 40
        port = daemon.port
    with socket.socket() as s:                           # stopped: the port is free again
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
