"""The serving core without sockets, threads or OpenCL: ticks in (from the NumPy twin), each viewer's next frames out.

These are the decisions the daemon's senders take (server/serve/weather_connection.py asks the core, nothing else):
which frame a viewer at a baseline gets, which weathers it is told first, when a keyframe replaces a delta.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.replica import AtlasReplica
from flatcloud.proto import bitplanes
from flatcloud.proto import messages
from flatcloud.server.serve.core import SCENE_TIMELINE, ServingCore, cells_refusal
from flatcloud.server.sim.scene import Smoothing, SmoothingKernel
from flatcloud.server.sim.twin import ReferenceSimulation
from helpers import small_scene

CELLS, ATLAS = messages.Codec.CELLS, messages.Codec.ATLAS


def fed(scene, cells=True):
    """A core made from the twin's tick 0, the cell codec primed as the first cell viewer primes it."""
    sim = ReferenceSimulation(scene)
    core = ServingCore(scene, sim.tick, sim.atlas())
    if cells:
        core.push_cells(sim.tick, bitplanes.pack(sim.state().cld))
    return sim, core


def step(sim, core, changed=None, cells=True):
    if changed is not None:
        sim.set_scene(changed)
    sim.step()
    core.push(sim.tick, sim.atlas(), bitplanes.pack(sim.state().cld) if cells else None, changed)


def test_a_joiner_gets_a_keyframe_then_deltas_and_nothing_once_at_the_newest_tick():
    sim, core = fed(small_scene(size=(16, 12, 6)))
    for _ in range(3):
        step(sim, core)
    rep = AtlasReplica(sim.scene.layout)
    first = core.next_send(ATLAS, None, 0)
    assert first is not None and first.frame.base_tick is None and first.scenes == ()
    assert rep.apply(messages.decode(first.frame.data)).hash_ok and rep.tick == 3
    assert core.next_send(ATLAS, 3, 0) is None                     # at the newest tick: nothing to send
    step(sim, core)
    nxt = core.next_send(ATLAS, 3, 0)
    assert nxt is not None and nxt.frame.base_tick == 3 and rep.apply(messages.decode(nxt.frame.data)).hash_ok
    assert np.array_equal(rep.atlas, sim.atlas())
    assert core.next_send(ATLAS, 3, 0).frame is nxt.frame           # encoded once, shared by every viewer at 3


def test_a_weather_change_is_told_before_the_first_frame_that_used_it():
    scene = small_scene(size=(16, 12, 6))
    sim, core = fed(scene)
    step(sim, core)
    windy = replace(scene, wind=(1.0, 2.0, 3.0))
    step(sim, core, windy)                                          # the step 1 -> 2 used the new wind
    rep = CellReplica(scene.layout, core.summary(scene, cells=True))
    key = core.next_send(CELLS, None, 0)
    assert key.scenes == ((2, windy),) and core.scene is windy      # the keyframe at 2 comes after its weather
    rep.scene_update(2, core.summary(windy, cells=True))
    assert rep.apply(messages.decode(key.frame.data)).hash_ok and np.array_equal(rep.atlas, sim.atlas())
    step(sim, core)
    nxt = core.next_send(CELLS, 2, 2)
    assert nxt.scenes == () and nxt.frame.base_tick == 2 and rep.apply(messages.decode(nxt.frame.data)).hash_ok
    assert core.scene_at(1) == (0, scene) and core.scene_at(2) == (2, windy) and core.scene_at(None) == (0, scene)


def test_a_smoothing_change_restarts_the_history_at_the_tick_before_it():
    scene = small_scene(size=(16, 12, 6))
    sim, core = fed(scene)
    step(sim, core)
    assert core.restart_tick == 0
    step(sim, core, replace(scene, wind=(0.0, 1.0, 1.0)))           # wind only: the history goes on
    assert core.restart_tick == 0
    step(sim, core, replace(scene, smoothing=Smoothing(2, 2, SmoothingKernel.BOX, 1)))
    assert core.restart_tick == 2
    assert ServingCore(scene, 7, sim.atlas(), restart_known=False).restart_tick is None   # after a resume: unknown


def test_a_cell_viewer_that_missed_a_forgotten_weather_starts_over_from_a_keyframe():
    scene = small_scene(size=(8, 8, 4))
    sim, core = fed(scene)
    for i in range(SCENE_TIMELINE + 2):                             # more changes than the timeline remembers
        step(sim, core, replace(scene, wind=(0.0, float(i % 3), 1.0)))
    told = 1                                                        # it was told the weather of tick 1, long forgotten
    send = core.next_send(CELLS, sim.tick - 1, told)
    assert send.frame.base_tick is None and send.scenes == (core.scene_at(send.frame.tick),)
    assert core.next_send(ATLAS, sim.tick - 1, told).frame.base_tick == sim.tick - 1   # the atlas codec needs no weather


def test_the_cell_encoder_idles_while_no_one_wants_it_and_a_viewer_primes_it():
    sim, core = fed(small_scene(size=(8, 8, 4)))
    step(sim, core)
    assert core.newest_for(CELLS) == 1 and not core.cells_idle
    step(sim, core, cells=False)                                    # the last cell viewer left: the ring is let go
    assert core.cells_idle and core.newest_for(CELLS) is None and core.newest_for(ATLAS) == 2
    core.push_cells(sim.tick, bitplanes.pack(sim.state().cld))     # a viewer came: the window fills again from here
    sends = []
    while not sends and sim.tick < 40:
        sends = [s for s in [core.next_send(CELLS, None, 0)] if s is not None]
        if not sends:
            step(sim, core)
    assert sends and sends[0].frame.base_tick is None and sim.tick - 2 < 2 * sim.scene.smoothing.frames
    rep = CellReplica(sim.scene.layout, core.summary(cells=True))
    assert rep.apply(messages.decode(sends[0].frame.data)).hash_ok and np.array_equal(rep.atlas, sim.atlas())


def test_a_scene_the_cell_codec_cannot_serve_exactly_is_served_in_the_atlas_codec():
    scene = replace(small_scene(size=(8, 8, 4)), smoothing=Smoothing(20, 2, SmoothingKernel.BOX, 1))
    assert "outside the scene format's bounds" in cells_refusal(scene)
    core = ServingCore(scene, 0, np.zeros(scene.layout.shape, np.uint16))
    assert core.codecs == (ATLAS,) and core.cells is None and core.refusal == cells_refusal(scene)
    with pytest.raises(ValueError, match="codecs must be"):
        ServingCore(scene, 0, np.zeros(scene.layout.shape, np.uint16), codecs=())
