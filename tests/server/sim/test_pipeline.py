"""The pipeline runs only what the scene asks for; counts are asserted, never timings."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import make_scene, random_state
from flatcloud.bench.sim import minimal_traffic, tick_traffic
from flatcloud.core.errors import BadInput
from flatcloud.server.sim.automaton import AUTOMATON_VARIANT_ENV, SUPPLY_VARIANT_ENV
from flatcloud.server.sim.pipeline import MAX_PENDING_EVENTS, Pipeline
from flatcloud.server.sim.scene import Effect, Ellipsoid
from flatcloud.server.sim.twin import ReferenceSimulation
from flatcloud.server.sim.state import CloudState

TICKS = 4


def launches_after(scene, ticks=TICKS, state=None, atlas_every_tick=True):
    p = Pipeline(scene, state)
    for _ in range(ticks):
        p.step()
        if atlas_every_tick:
            p.enqueue_atlas()
    p.sync()
    return p, p.launch_counts()


def test_all_effects_each_launch_every_tick():
    _, counts = launches_after(make_scene())
    assert counts["growth"] == TICKS and counts["extinction"] == TICKS and counts["atlas"] == TICKS
    assert counts["automaton"] == TICKS           # one fused launch a tick does growth, extinction, supply and wind
    assert counts["supply"] == TICKS              # hum and act both inside it
    assert counts["smoothing"] == 4 * TICKS       # ring copy + t, x, y passes
    assert counts["wind"] > 0


def test_separate_automaton_kernels_each_launch_every_tick(monkeypatch):
    monkeypatch.setenv(AUTOMATON_VARIANT_ENV, "separate")
    _, counts = launches_after(make_scene())
    assert "automaton" not in counts
    assert counts["growth"] == TICKS and counts["extinction"] == TICKS
    assert counts["supply"] == 2 * TICKS          # one skip-sampling launch for hum, one for act


def test_an_unknown_automaton_variant_is_refused(monkeypatch):
    monkeypatch.setenv(AUTOMATON_VARIANT_ENV, "fast")
    with pytest.raises(BadInput, match="FLATCLOUD_AUTOMATON='fast' is not an automaton variant"):
        Pipeline(make_scene((8, 8, 4)))


def test_an_unknown_supply_variant_is_refused(monkeypatch):
    monkeypatch.setenv(SUPPLY_VARIANT_ENV, "uint8")
    with pytest.raises(BadInput, match="FLATCLOUD_SUPPLY='uint8' is not a supply variant"):
        Pipeline(make_scene((8, 8, 4)))


def test_supply_alone_runs_only_over_its_box():
    # no growth, extinction or wind: nothing to fuse, the supply kernel works in place over its words
    e = Ellipsoid(center=(60, 17, 4), radii=(9, 3, 2), p_ext=0.0, p_hum=0.6, p_act=0.3)
    p, counts = launches_after(make_scene((65, 19, 6), effects=["supply"], p_hum=0.0, p_act=0.0, ellipsoids=(e,)))
    assert "automaton" not in counts and p.automaton.spare is None
    assert counts["supply"] == 2 * TICKS
    assert p.stats["supply"].work_items < 2 * TICKS * 3 * 19 * 6


def test_growth_at_its_fixed_point_leaves_the_fused_launch_to_the_other_effects():
    scene = make_scene((24, 16, 6), effects=["growth", "extinction"])
    p, counts = launches_after(scene, ticks=6, atlas_every_tick=False)   # empty state: act' never has a bit
    assert counts["automaton"] == 6 and counts["extinction"] == 6
    assert p.stats["growth"].skipped > 0 and counts["growth"] + p.stats["growth"].skipped == 6


@pytest.mark.parametrize("off", list(Effect), ids=lambda e: e.value)
def test_an_effect_that_is_off_builds_and_enqueues_nothing(off):
    scene = make_scene(effects=set(Effect) - {off})
    p, counts = launches_after(scene)
    stage = {"smoothing": "smoothing"}.get(off.value, off.value)
    assert counts.get(stage, 0) == 0
    built = p.smoothing.enabled if off is Effect.SMOOTHING else getattr(p.automaton, off.value)
    assert built in (None, False)
    for other in set(Effect) - {off}:
        if other is not Effect.SMOOTHING:
            assert counts.get(other.value, 0) > 0, other
    assert counts["atlas"] == TICKS


def test_wind_with_zero_speed_and_supply_with_zero_probability_build_nothing():
    scene = make_scene(wind=(0.0,), p_hum=0.0, p_act=0.0, ellipsoids=())
    p, counts = launches_after(scene)
    assert p.automaton.wind is None and p.automaton.supply is None
    assert "wind" not in counts and "supply" not in counts


def test_fractional_wind_skips_ticks_on_which_nothing_moves():
    scene = make_scene(effects=["wind"], wind=(0.25,))
    p, counts = launches_after(scene, ticks=8)
    assert counts["wind"] == 2 * 2                # shift upload + kernel, on 2 of 8 ticks
    assert p.stats["wind"].skipped == 6


def test_growth_stops_paying_at_the_fixed_point():
    # vapour everywhere, one act cell, no supply: act sweeps through the vapour, uses it up, and growth then stops
    scene = make_scene((24, 16, 6), effects=["growth", "extinction", "smoothing"])
    state = CloudState.empty(scene.shape)
    state.hum[:] = True
    state.act[3, 8, 10] = True
    p, cpu = Pipeline(scene, state), ReferenceSimulation(scene, state)
    for _ in range(40):
        p.step()
        cpu.step()
    assert p.state().equals(cpu.state())
    assert not p.state().act.any()
    growth = p.stats["growth"]
    assert growth.skipped > 0 and growth.launches + growth.skipped == 40
    assert growth.launches < 40


def test_growth_keeps_running_while_act_can_be_supplied():
    scene = make_scene(effects=["growth", "supply"], p_act=0.001)
    p, counts = launches_after(scene, ticks=20, atlas_every_tick=False)
    assert counts["growth"] == 20 and p.stats["growth"].skipped == 0


def test_atlas_is_computed_on_demand_only():
    scene = make_scene()
    p, counts = launches_after(scene, ticks=10, atlas_every_tick=False)
    assert counts["atlas"] == 0 and counts["smoothing"] == 10     # only the history copies
    p.atlas()
    p.atlas()                                                      # same tick: no second launch
    assert p.launch_counts()["atlas"] == 1 and p.launch_counts()["smoothing"] == 13
    p.density()
    assert p.launch_counts()["density"] == 1 and p.launch_counts()["smoothing"] == 13   # reuses this tick's passes


def test_same_seed_same_state_different_seed_different_state():
    runs = {}
    for key, seed in (("a", 5), ("b", 5), ("c", 6)):
        p = Pipeline(make_scene((40, 20, 8), seed=seed))
        p.step(15)
        runs[key] = (p.state(), p.atlas())
    assert runs["a"][0].equals(runs["b"][0]) and np.array_equal(runs["a"][1], runs["b"][1])
    assert not runs["a"][0].equals(runs["c"][0]) and not np.array_equal(runs["a"][1], runs["c"][1])


def test_starting_tick_selects_the_draws():
    # counter-based randomness: running 10 ticks from tick 0 equals 5 ticks, then 5 more from that state
    scene = make_scene((30, 10, 4), effects=["growth", "extinction", "supply", "wind"])
    whole = Pipeline(scene)
    whole.step(10)
    half = Pipeline(scene)
    half.step(5)
    resumed = Pipeline(scene, half.state())
    resumed.step(5)
    assert resumed.state().equals(whole.state())


def test_pending_events_stay_bounded():
    p = Pipeline(make_scene((8, 8, 4)))
    p.step(MAX_PENDING_EVENTS)
    assert len(p.log.pending) <= MAX_PENDING_EVENTS + 16


def test_reset_refuses_a_state_of_another_grid():
    p = Pipeline(make_scene((8, 8, 4)))
    with pytest.raises(ValueError, match="does not match"):
        p.reset(random_state((8, 8, 4)))


def test_traffic_model_counts_only_built_stages(monkeypatch):
    p = Pipeline(make_scene(effects=["growth", "smoothing"]))
    traffic = tick_traffic(p, cloud_cells=0)
    assert set(traffic) == {"automaton", "smoothing", "atlas"}       # the fused pass: planes in and out once
    assert traffic["automaton"] == 6 * p.automaton.plane_bytes
    monkeypatch.setenv(AUTOMATON_VARIANT_ENV, "separate")
    p = Pipeline(make_scene(effects=["growth", "extinction", "smoothing"]))
    traffic = tick_traffic(p, cloud_cells=10)
    assert set(traffic) == {"growth", "extinction", "smoothing", "atlas"}
    assert traffic["growth"] == 6 * p.automaton.plane_bytes and traffic["extinction"] == 2 * p.automaton.plane_bytes + 40


def test_minimal_traffic_is_the_planes_the_window_and_the_atlas():
    scene = make_scene(frames=3)
    p = Pipeline(scene)
    minimal, traffic = minimal_traffic(p), tick_traffic(p, cloud_cells=0)
    P, atlas = p.automaton.plane_bytes, p.smoothing.atlas_buf.size
    assert minimal == {"automaton": 6 * P, "smoothing": 3 * P, "atlas": atlas}
    assert sum(minimal.values()) < sum(traffic.values())
    plain = Pipeline(make_scene(effects=["growth"]))
    assert minimal_traffic(plain) == {"automaton": 6 * P, "smoothing": P, "atlas": atlas}


def test_spread_smoothing_does_a_slab_per_tick():
    n = 4
    scene = make_scene((16, 8, 12), spread=n)
    p = Pipeline(scene)
    passes = scene.cells // p.smoothing.lanes + 3 * scene.cells   # t (a work-item per word of lanes), x, y, z
    assert p.smoothing.lanes == 2                                   # spread sums are uint16: two to a word
    assert p.stats["smoothing"].work_items == passes               # reset smooths the initial state whole
    p.step(n - 1)                                   # jobs start on multiples of n: ticks 1..3 only keep history
    p.sync()
    assert p.stats["smoothing"].work_items == passes
    before = p.stats["smoothing"].work_items
    for _ in range(2 * n):                          # two whole jobs, ticks 4..11
        p.step()
        p.enqueue_atlas()
    p.sync()
    per_tick = (p.stats["smoothing"].work_items - before) / (2 * n)
    assert per_tick == passes / n                   # t, x, y and z passes over one slab of 12/4 layers
    assert p.stats["atlas"].launches == 2 * n and p.stats["atlas"].work_items == 2 * n * scene.cells   # one blend per tick
    unspread = Pipeline(make_scene((16, 8, 12)))
    unspread.step()
    unspread.enqueue_atlas()
    unspread.sync()
    assert unspread.smoothing.lanes == 4
    assert unspread.stats["smoothing"].work_items == scene.cells // 4 + 2 * scene.cells    # t, x, y; z is the atlas pass


@pytest.mark.parametrize("supply, tables", [("profiles", 2), ("cells", 4)])
def test_the_fused_kernel_takes_only_the_effects_the_scene_asks_for(monkeypatch, supply, tables):
    # planes in and out (6); growth: flag, tag, on (3); extinction: thresholds, keys (3);
    # a supplied variable: its tables (profiles: words, profiles; cells: word, max, first, cell) and 4 keys; wind: shifts
    monkeypatch.setenv(SUPPLY_VARIANT_ENV, supply)
    p = Pipeline(make_scene(effects=["growth", "smoothing"]))
    assert p.automaton.fused[False].num_args == 6 + 3 and p.automaton.fused[True] is None
    p = Pipeline(make_scene(effects=["extinction", "wind"], wind=(1,)))
    assert p.automaton.fused[False].num_args == 6 + 3 and p.automaton.fused[True].num_args == 6 + 3 + 1
    p = Pipeline(make_scene(effects=["growth", "extinction", "supply", "wind"]))
    assert len(p.automaton.supplies) == 2 and p.automaton.fused[True].num_args == 6 + 3 + 3 + 2 * (tables + 4) + 1
