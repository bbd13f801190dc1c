"""The cell codec offline: the server's cell encoder and the viewer's CellReplica over every smoothing setting the
scene format allows (sampled), weather changes mid-stream, lagging and joining viewers, and hostile cell frames."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from flatcloud.client.cell_replica import keyframe_bound, step_bound
from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.proto.cell_stream import spread_state
from flatcloud.proto.smoothing import Smoothing, SmoothingHistory, SmoothingKernel
from flatcloud.server.sim.scene import Ellipsoid, SceneError, scene_from_dict, scene_to_dict
from flatcloud.server.serve.core import cells_refusal
from helpers import TESTS, Room, small_scene, summary


def settings_space():
    """Every (kernel, radius, frames, spread) of the scene format: the valid ones and the ones it refuses."""
    valid, refused = [], []
    for kernel, r, f, s in itertools.product(SmoothingKernel, range(limits.MAX_SMOOTHING_RADIUS + 1),
                                             range(1, limits.MAX_SMOOTHING_FRAMES + 1), range(1, limits.MAX_SMOOTHING_SPREAD + 1)):
        sm = Smoothing(r, f, kernel, s)
        (valid if sm.total_weight() * s < limits.MAX_SMOOTHING_WEIGHT else refused).append(sm)
    return valid, refused


def sampled_settings():
    """A covering sample: every radius, frames and spread value with each kernel (the largest valid partner for the
    others), plus the corners; deterministic."""
    valid, _ = settings_space()
    rng = np.random.default_rng(9)
    picked = {}
    for kernel in SmoothingKernel:
        mine = [sm for sm in valid if sm.kernel is kernel]
        for attr, values in (("radius", range(9)), ("frames", range(1, 17)), ("spread", range(1, 17))):
            for v in values:
                options = [sm for sm in mine if getattr(sm, attr) == v]
                if options:
                    sm = options[int(rng.integers(len(options)))]
                    picked[sm] = None
        picked[max(mine, key=lambda sm: (sm.total_weight() * sm.spread, sm.spread))] = None
    picked[Smoothing(0, 1, SmoothingKernel.BOX, 1)] = None
    return list(picked)


def test_the_sample_covers_every_value_of_the_format():
    sample, (valid, _) = sampled_settings(), settings_space()
    for kernel in SmoothingKernel:
        mine = [sm for sm in sample if sm.kernel is kernel]
        allowed = [sm for sm in valid if sm.kernel is kernel]
        for attr in ("radius", "frames", "spread"):
            assert {getattr(sm, attr) for sm in mine} == {getattr(sm, attr) for sm in allowed}
    assert {sm.radius for sm in sample} == set(range(9)) and {sm.spread for sm in sample} == set(range(1, 17))


def test_settings_the_format_refuses_never_reach_a_viewer():
    """The documented fallback: past the 32-bit weight limit the scene file is refused (so is a change), a scene built in
    code is served with the atlas codec only (cells_refusal), and a viewer refuses such settings in a Welcome."""
    valid, refused = settings_space()
    assert len(valid) + len(refused) == 2 * 9 * 16 * 16 and all(sm.kernel is SmoothingKernel.GAUSSIAN for sm in refused)
    base = small_scene(size=(12, 8, 4))
    for sm in refused[:: max(1, len(refused) // 12)]:
        doc = scene_to_dict(base)
        doc["smoothing"] = {"radius": sm.radius, "frames": sm.frames, "kernel": sm.kernel.value, "spread": sm.spread}
        with pytest.raises(SceneError, match="32-bit limit"):
            scene_from_dict(doc)
        assert "32-bit limit" in cells_refusal(replace(base, smoothing=sm))
        with pytest.raises(messages.ProtocolError, match="32-bit limit"):
            messages.decode(messages.encode(messages.Welcome(summary(replace(base, smoothing=sm)), codec=messages.Codec.CELLS)))
    assert all(cells_refusal(replace(base, smoothing=sm)) is None for sm in valid[::37])


@pytest.mark.parametrize("sm", sampled_settings(), ids=str)
def test_every_smoothing_setting_is_exact(sm):
    """A viewer from the start, one that reads every third tick (multi-step deltas), and joiners at consecutive ticks
    (keyframes at every spread phase) all hash right and equal the offline atlas at every frame."""
    scene = replace(small_scene(size=(12, 9, 5), wind=(0.0, 0.5, -1.0, 2.25)), smoothing=sm)
    room = Room(scene)
    room.join()
    room.join(period=3)
    joins = set(range(3, 3 + min(2 * sm.spread + 1, 12)))
    for t in range(1, max(joins) + sm.frames + sm.spread + 4):
        if t in joins:
            room.join()
        room.tick()
    assert all(v[4] >= 1 for v in room.viewers) and room.viewers[0][3] == 1       # one keyframe, then deltas only


def test_16_bit_atlas_with_spread_is_exact():
    scene = replace(small_scene(size=(20, 10, 7), bits=16), smoothing=Smoothing(2, 3, SmoothingKernel.GAUSSIAN, 3))
    room = Room(scene)
    room.join()
    room.join(period=4)
    for t in range(1, 30):
        if t == 11:
            room.join()
        room.tick()
    assert room.truth[29].dtype == np.uint16 and room.truth[29].max() > 255


def test_weather_changes_mid_stream_are_followed_exactly():
    """Wind (fractional, negative), effects, probabilities, ellipsoids and smoothing change while viewers at different
    paces follow; a smoothing change restarts the history on both sides at the same tick."""
    scene = small_scene(size=(24, 12, 6))
    room = Room(scene)
    room.join()
    room.join(period=2)
    room.join(period=5)
    changes = {
        4: lambda s: replace(s, wind=(2.0, -1.5, 1 / 3)),
        7: lambda s: replace(s, smoothing=Smoothing(2, 3, SmoothingKernel.GAUSSIAN, 3)),
        8: lambda s: replace(s, wind=(0.25,)),                      # the step after a restart, with a new wind
        12: lambda s: s.with_effects({e.value for e in s.effects} - {"smoothing"}),
        15: lambda s: s.with_effects({e.value for e in s.effects} | {"smoothing"}),
        16: lambda s: replace(s, ellipsoids=(Ellipsoid((5.0, 5.0, 2.0), (4.0, 4.0, 2.0), 0.0, 0.6, 0.3),), p_ext=0.05),
        19: lambda s: replace(s, smoothing=Smoothing(1, 2, SmoothingKernel.BOX, 2)),
        20: lambda s: s.with_effects({e.value for e in s.effects} - {"wind"}),
        23: lambda s: replace(s.with_effects({e.value for e in s.effects} | {"wind"}), wind=(-1.0, 0.5)),
        24: lambda s: replace(s, smoothing=Smoothing(0, 1, SmoothingKernel.BOX, 1)),
    }
    for t in range(1, 40):
        if t in changes:
            room.change(changes[t](room.sim.scene))
        if t == 18:
            room.join()                 # joins between changes: keyframe, then it follows the next ones
        room.tick()
    assert [v[3] for v in room.viewers] == [1, 1, 1, 1]           # never a resync


def test_spread_state_is_the_histories_own():
    """spread_state (what the encoder writes) equals SmoothingHistory's bookkeeping after any restart."""
    rng = np.random.default_rng(3)
    for spread in (2, 3, 5, 16):
        for restart in (0, 1, spread - 1, spread, 2 * spread + 1):
            sm = Smoothing(1, 2, SmoothingKernel.BOX, spread)
            h = SmoothingHistory(sm, rng.random((2, 2, 3)) < 0.5, restart)
            for t in range(restart + 1, restart + 5 * spread):
                h.push(rng.random((2, 2, 3)) < 0.5, t)
                st = spread_state(spread, restart, t)
                assert t - st.published_age == h.published_tick


def test_frames_are_encoded_once_and_shared():
    scene = small_scene(size=(16, 8, 4))
    room = Room(scene)
    for _ in range(3):
        room.tick()
    enc = room.encoder
    a, b = enc.frame_for(1), enc.frame_for(1)
    assert a is b and a.base_tick == 1 and len(messages.decode(a.data).steps) == 2
    assert enc.frame_for(None) is enc.frame_for(None)
    assert enc.frame_for(enc.newest) is None
    assert enc.frame_for(enc.newest - messages.MAX_CELL_STEPS - 1).base_tick is None    # out of the ring: a keyframe


# -- hostile cell frames -------------------------------------------------------------------

def streaming_replica():
    scene = replace(small_scene(size=(16, 8, 4)), smoothing=Smoothing(1, 2, SmoothingKernel.BOX, 2))
    room = Room(scene)
    room.join()
    for _ in range(4):
        room.tick()
    rep = room.viewers[0][0]
    room.sim.step()
    room.push()
    delta = messages.decode(room.encoder.frame_for(rep.tick).data)
    key = messages.decode(room.encoder.frame_for(None).data)
    return rep, delta, key, room


def test_frame_fields_that_do_not_fit_the_grid_are_refused_before_decompressing(monkeypatch):
    rep, delta, key, _ = streaming_replica()
    from flatcloud.proto import cells, varint_streams

    def no(*a, **k):
        raise AssertionError("decompressed before the sizes were checked")
    for module in (cells, varint_streams):
        for name in ("checked_decompress", "decompressed_pieces"):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, no)
    atlas, tick = rep.atlas.copy(), rep.tick
    big = step_bound(rep.shape) + 1
    with pytest.raises(messages.ProtocolError, match=f"step 0 of {big} bytes") as info:
        rep.apply(replace(delta, steps=(b"\x00" * big,)))
    assert info.value.code is messages.ErrorCode.TOO_LARGE
    assert not rep.valid                     # refused: it waits for a keyframe
    big_key = keyframe_bound(rep.shape, 2, 2) + 1
    with pytest.raises(messages.ProtocolError, match=f"cell keyframe of {big_key} bytes"):
        rep.apply(replace(key, payload=b"\x00" * big_key))
    rep.valid = True
    with pytest.raises(messages.ProtocolError, match="carries"):
        rep.apply(replace(delta, steps=delta.steps * 2))
    assert rep.tick == tick and np.array_equal(rep.atlas, atlas) and not rep.valid


def test_a_delta_on_another_baseline_is_refused():
    rep, delta, key, _ = streaming_replica()
    with pytest.raises(ValueError, match="does not apply"):
        rep.apply(replace(delta, base_tick=delta.base_tick - 1))


def test_mutated_cell_frames_are_refused_or_fail_the_hash_and_nothing_is_shown():
    """Flip bits, truncate and extend the payloads of real frames: each is refused (ProtocolError) or applies with a
    hash mismatch; either way the replica keeps its last good atlas, and a keyframe makes it valid again."""
    rep, delta, key, room = streaming_replica()
    rng = np.random.default_rng(77)
    good_atlas, good_tick = rep.atlas.copy(), rep.tick
    plane, history = rep.plane, rep.history
    outcomes = {"refused": 0, "hash": 0}
    for n in range(300):
        target = delta if n % 2 else key
        payload = bytearray(target.steps[0] if target is delta else target.payload)
        kind = n % 3
        if kind == 0 and payload:
            for _ in range(int(rng.integers(1, 4))):
                payload[int(rng.integers(0, len(payload)))] ^= 1 << int(rng.integers(0, 8))
        elif kind == 1:
            payload = payload[: int(rng.integers(0, len(payload)))]
        else:
            payload += rng.bytes(int(rng.integers(1, 9)))
        frame = replace(delta, steps=(bytes(payload),)) if target is delta else replace(key, payload=bytes(payload))
        rep.valid, rep.tick, rep.plane, rep.history, rep.atlas = True, good_tick, plane, history, good_atlas.copy()
        try:
            applied = rep.apply(frame)
        except messages.ProtocolError:
            outcomes["refused"] += 1
        else:
            if applied.hash_ok:
                continue            # a flip that changes nothing the atlas depends on (rare, but exact)
            outcomes["hash"] += 1
        assert not rep.valid and rep.tick == good_tick and np.array_equal(rep.atlas, good_atlas)
    assert outcomes["refused"] > 100
    applied = rep.apply(key)
    assert applied.hash_ok and rep.valid and np.array_equal(rep.atlas, room.truth[key.tick])


def test_a_scene_update_without_cell_settings_is_refused():
    rep, *_ = streaming_replica()
    with pytest.raises(messages.ProtocolError, match="without cell settings"):
        rep.scene_update(9, replace(summary(small_scene(size=(16, 8, 4))), cells=None))


_CONCURRENT = r'''
import sys, threading, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from flatcloud.proto import bitplanes
from flatcloud.server.encode.cell_encoder import CellEncoder
from flatcloud.server.serve.core import step_rule
from flatcloud.server.sim.twin import ReferenceSimulation
from helpers import small_scene

scene = small_scene(size=(96, 96, 16))
sim = ReferenceSimulation(scene)
planes = []
for _ in range(8):
    sim.step()
    planes.append(bitplanes.pack(sim.state().cld))
enc = CellEncoder(scene.shape, 1 << 20)
rule, zero = step_rule(scene), np.zeros(scene.nz, np.int32)
done = threading.Event()

def frames():
    while not done.is_set():
        enc.frame_for(None)

reader = threading.Thread(target=frames)
reader.start()
tick, end = 0, time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    tick += 1
    enc.push(tick, planes[tick % len(planes)], zero, rule, 0, bytes(16))
done.set()
reader.join()
print(tick)
'''


def test_the_tick_thread_and_a_sender_encode_at_once_without_sharing_a_compressor():
    """push() (the tick thread) compresses its step while frame_for() (a sender) compresses a keyframe: with one zstd
    compressor for both the process crashed (a segfault in CI).  In a child process, so a crash fails this test alone."""
    import subprocess
    import sys

    tests = TESTS
    r = subprocess.run([sys.executable, "-c", _CONCURRENT, str(tests), "3"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"exit {r.returncode}: {r.stderr[-2000:]}"
    assert int(r.stdout.split()[-1]) > 10
