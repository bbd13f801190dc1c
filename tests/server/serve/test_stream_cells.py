"""The cell codec over localhost: viewers of both codecs on one server, late, stalled and 16-bit viewers, weather changes
mid-stream, protocol v1 viewers unchanged, and a server that waits for its viewers."""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import replace

import numpy as np
from websockets.asyncio.client import connect

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.session import StreamViewer
from flatcloud.proto import messages
from flatcloud.proto.delta import atlas_hash
from flatcloud.proto.session import ViewerSession, pick_codec
from flatcloud.server.sim.scene import Effect, Ellipsoid, Smoothing, SmoothingKernel
from flatcloud.server.serve.service import WeatherService
from helpers import BareViewer, offline_atlases, small_scene, wait_for

CELLS, ATLAS = (messages.Codec.CELLS,), (messages.Codec.ATLAS,)


async def follow(url, name, until, sink, codecs=(messages.Codec.CELLS, messages.Codec.ATLAS), stall_at=None, stall_s=0.0):
    viewer = StreamViewer(url, name, reconnect=False, codecs=codecs)
    async with contextlib.aclosing(viewer.updates()) as stream:
        async for u in stream:
            sink.append((u, viewer.replica.atlas.copy()))
            if stall_at is not None and u.tick >= stall_at:
                stall_at = None
                await asyncio.sleep(stall_s)         # reads nothing: the server skips ticks for it
            if u.tick >= until:
                break
    return viewer


def test_pick_codec():
    assert pick_codec((), (messages.Codec.CELLS, messages.Codec.ATLAS)) is messages.Codec.UNSPECIFIED        # v1: atlas, no codec field
    assert pick_codec((messages.Codec.ATLAS, messages.Codec.CELLS), (messages.Codec.CELLS, messages.Codec.ATLAS)) is messages.Codec.CELLS
    assert pick_codec((messages.Codec.CELLS, messages.Codec.ATLAS), (messages.Codec.ATLAS,)) is messages.Codec.ATLAS
    assert pick_codec(CELLS, ATLAS) is messages.Codec.CELLS                                     # not offered: the server refuses


def test_four_cell_viewers_match_the_offline_run_at_every_frame():
    """One from the start, one late, one stalled 3 s (it falls out of the ring: keyframe), and one on a 16-bit scene."""
    scene = replace(small_scene(tick_hz=50.0), smoothing=Smoothing(1, 3, SmoothingKernel.GAUSSIAN, 1))
    deep = replace(small_scene(tick_hz=50.0, size=(24, 16, 9), bits=16), smoothing=Smoothing(1, 2, SmoothingKernel.BOX, 3))
    end = 300
    truth, truth16 = offline_atlases(scene, end + 10), offline_atlases(deep, 130)

    async def main():
        async with WeatherService(scene, port=0, max_ticks=end + 10) as svc, WeatherService(deep, port=0, max_ticks=130) as svc16:
            sinks = [[] for _ in range(4)]
            first = asyncio.create_task(follow(svc.url, "first", end, sinks[0]))
            stalled = asyncio.create_task(follow(svc.url, "stalled", end, sinks[2], stall_at=20, stall_s=3.0))
            bits16 = asyncio.create_task(follow(svc16.url, "sixteen", 120, sinks[3]))
            await wait_for(lambda: svc.tick >= 60)
            late = asyncio.create_task(follow(svc.url, "late", end, sinks[1]))
            viewers = await asyncio.gather(first, late, stalled, bits16)
            return sinks, viewers, svc.cells.stats, svc.stats.ticks

    sinks, viewers, stats, ticks = asyncio.run(main())
    for name, sink, t in zip(("first", "late", "stalled", "sixteen"), sinks, (truth, truth, truth, truth16)):
        assert sink and all(u.codec == "cells" and u.hash_ok for u, _ in sink), name
        for u, atlas in sink:
            assert np.array_equal(atlas, t[u.tick]), f"{name}: replica differs from the offline run at tick {u.tick}"
    assert sinks[1][0][0].kind == "keyframe" and sinks[1][0][0].tick >= 60
    assert sinks[3][0][1].dtype == np.uint16 and isinstance(viewers[3].replica, CellReplica)
    assert all(v.resyncs == 0 for v in viewers)
    assert stats.deltas <= 3 * ticks + 10          # once per tick and baseline, not per viewer


def stalled_run(stall_s: float, tick_hz: float, min_ticks: int = 0):
    """A noisy 128x128x32 scene (steps of tens of KB) and a cell viewer with a tiny socket buffer that stops reading
    for ``stall_s``: the server skips ticks for it, then brings it to the newest tick exactly."""
    noisy = Ellipsoid((63.5, 63.5, 15.5), (200.0, 200.0, 100.0), 0.3, 0.5, 0.5)
    scene = small_scene(tick_hz=tick_hz, size=(128, 128, 32), ellipsoids=(noisy,))

    async def main():
        async with WeatherService(scene, port=0) as svc:
            await wait_for(lambda: svc.tick > 5)
            async with BareViewer(svc.url, "stalled", rcvbuf=4096, codecs=CELLS) as stalled:
                while stalled.replica is None or stalled.replica.tick is None:
                    await stalled.read_one()
                server_side = next(v for v in svc.viewers if v.name == "stalled")
                await asyncio.sleep(stall_s)
                if min_ticks:       # count the ticks from when the sender is blocked (the kernel's buffers are full)
                    await wait_for(lambda: server_side.ws.transport.get_write_buffer_size() > 0, timeout=60)
                    t_block = svc.tick
                    await wait_for(lambda: svc.tick > t_block + min_ticks, timeout=60)
                while stalled.replica.tick < svc.tick - 2:
                    await stalled.read_one()
                exact = np.array_equal(stalled.replica.atlas, svc.encoder.atlas(stalled.replica.tick))
                return stalled, exact, server_side

    return asyncio.run(main())


def test_a_cell_viewer_stalled_3_s_falls_out_of_the_ring_and_gets_a_keyframe():
    stalled, exact, viewer = stalled_run(3.0, 40.0, min_ticks=messages.MAX_CELL_STEPS + 8)
    assert exact and stalled.replica.valid and all(ok for _, ok in stalled.applied)
    assert viewer.keyframes_sent >= 2                                  # past the 64-step ring: a keyframe
    assert any(k == "keyframe" for k, _, _ in stalled.frames[1:])


def test_a_cell_viewer_stalled_inside_the_ring_gets_every_missed_step():
    stalled, exact, viewer = stalled_run(0.0, 40.0, min_ticks=10)
    assert exact and stalled.replica.valid and all(ok for _, ok in stalled.applied)
    multi = [t - b for k, b, t in stalled.frames if k == "delta" and t - b > 1]
    assert multi and max(multi) >= 10            # the missed ticks came as one delta carrying every step


def test_a_mixed_room_is_exact_and_v1_viewers_get_todays_bytes():
    """Cell and atlas viewers on one server, plus a protocol v1 viewer (a Hello without codecs): every frame exact; the v1
    viewer's Welcome has no codec and no cell settings, and its frames are the atlas viewer's frames, byte for byte."""
    scene = small_scene(tick_hz=50.0)
    truth = offline_atlases(scene, 140)

    async def v1(url, until):
        frames = []
        async with connect(url, compression=None, max_size=None, ping_interval=None) as ws:
            await ws.send(messages.encode(messages.Hello(1, "", "v1")))      # what a v1 viewer sends: no codecs field at all
            while True:
                data = await ws.recv()
                frames.append(data)
                msg = messages.decode(data)
                if isinstance(msg, (messages.Keyframe, messages.Delta)) and msg.tick >= until:
                    return frames

    async def main():
        async with WeatherService(scene, port=0, max_ticks=140) as svc:
            sinks = [[] for _ in range(4)]
            tasks = [follow(svc.url, "cells-a", 120, sinks[0], CELLS), follow(svc.url, "cells-b", 120, sinks[1]),
                     follow(svc.url, "atlas-a", 120, sinks[2], ATLAS), follow(svc.url, "atlas-b", 120, sinks[3], ATLAS)]
            *viewers, raw = await asyncio.gather(*tasks, v1(svc.url, 120))
            return sinks, raw, svc.summary()

    sinks, raw, summary = asyncio.run(main())
    for sink, codec in zip(sinks, ("cells", "cells", "atlas", "atlas")):
        assert all(u.codec == codec and u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a in sink)
    welcome = raw[0]
    assert welcome == messages.encode(messages.Welcome(summary, messages.decode(welcome).epoch, messages.decode(welcome).server))
    decoded = messages.decode(welcome)
    assert decoded.codec is messages.Codec.UNSPECIFIED and decoded.scene.cells is None
    seen = [u for u, _ in sinks[2]]
    atlas_sizes = {b.tick: b.wire_bytes for a, b in zip(seen, seen[1:]) if b.kind == "delta" and b.tick == a.tick + 1}
    same = 0
    for data in raw[2:]:
        msg = messages.decode(data)
        assert isinstance(msg, messages.Delta) and atlas_hash(truth[msg.tick]) == msg.atlas_hash
        if msg.tick in atlas_sizes and msg.base_tick == msg.tick - 1:
            assert len(data) == atlas_sizes[msg.tick]      # the shared atlas frame itself
            same += 1
    assert same > 10
    cell_bytes = np.median([u.wire_bytes for u, _ in sinks[0] if u.kind == "delta"])
    atlas_bytes = np.median([u.wire_bytes for u, _ in sinks[2] if u.kind == "delta"])
    assert cell_bytes < atlas_bytes


def test_weather_changes_reach_cell_viewers_exactly():
    """Wind, effects, ellipsoids and smoothing changed through the API while a cell viewer and an atlas viewer follow:
    the cell viewer never fails its hash, and both show the same atlas at every tick both saw."""
    scene = small_scene(tick_hz=40.0)

    async def main():
        async with WeatherService(scene, port=0) as svc:
            sinks = [[], []]
            tasks = [asyncio.create_task(follow(svc.url, "cells", 10**9, sinks[0], CELLS)),
                     asyncio.create_task(follow(svc.url, "atlas", 10**9, sinks[1], ATLAS))]
            await wait_for(lambda: all(len(s) > 3 for s in sinks))
            steps = [lambda: svc.set_wind([2.0, -0.5, 1 / 3]), lambda: svc.set_effects(["growth", "extinction", "supply", "wind"]),
                     lambda: svc.add_ellipsoid((10, 8, 4), (5, 5, 3), p_ext=0.0, p_hum=0.6, p_act=0.3),
                     lambda: svc.set_effects([e.value for e in Effect]), lambda: svc.set_wind([0.25]),
                     lambda: svc.set_probabilities(p_ext=0.2)]
            for change in steps:
                change()
                t = svc.tick
                await wait_for(lambda: all(s[-1][0].tick > t + 3 for s in sinks))
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            return sinks

    sinks = asyncio.run(main())
    assert all(u.hash_ok for s in sinks for u, _ in s)
    assert sum(u.kind == "keyframe" for u, _ in sinks[0]) == 1       # followed every change without a resync
    atlas = {u.tick: a for u, a in sinks[1]}
    common = [(u, a) for u, a in sinks[0] if u.tick in atlas]
    assert len(common) > 20 and all(np.array_equal(a, atlas[u.tick]) for u, a in common)


def test_a_smoothing_change_restarts_both_sides_at_the_same_tick():
    """The smoothing changed at run time (``set_smoothing``) three times: the cell viewer follows exactly, no resync."""
    scene = small_scene(tick_hz=40.0)

    async def main():
        async with WeatherService(scene, port=0) as svc:
            sinks = [[], []]
            tasks = [asyncio.create_task(follow(svc.url, "cells", 10**9, sinks[0], CELLS)),
                     asyncio.create_task(follow(svc.url, "atlas", 10**9, sinks[1], ATLAS))]
            await wait_for(lambda: all(len(s) > 3 for s in sinks))
            for sm in (dict(radius=2, frames=3, kernel="gaussian", spread=3), dict(radius=0, frames=1, kernel="box", spread=1),
                       dict(radius=1, frames=4, spread=2)):
                svc.set_smoothing(**sm)
                t = svc.tick
                await wait_for(lambda: all(s[-1][0].tick > t + 8 for s in sinks))
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            return sinks

    sinks = asyncio.run(main())
    assert all(u.hash_ok for s in sinks for u, _ in s)
    assert sum(u.kind == "keyframe" for u, _ in sinks[0]) == 1
    atlas = {u.tick: a for u, a in sinks[1]}
    assert all(np.array_equal(a, atlas[u.tick]) for u, a in sinks[0] if u.tick in atlas)


def test_no_common_codec_is_refused_clearly():
    async def main():
        async with WeatherService(small_scene(), port=0, codecs=ATLAS) as svc:
            async with connect(svc.url, compression=None, ping_interval=None) as ws:
                await ws.send(ViewerSession(viewer_name="cells-only", codecs=CELLS).data_to_send()[0])
                return messages.decode(await ws.recv())

    reply = asyncio.run(main())
    assert reply.code is messages.ErrorCode.UNSUPPORTED_VERSION and "no common codec" in reply.message


def test_the_server_waits_for_its_viewers_before_the_first_tick():
    async def main():
        async with WeatherService(small_scene(), port=0, wait_viewers=2, wait_timeout_s=30) as svc:
            await asyncio.sleep(0.5)
            before = svc.stats.ticks
            sinks = [[], []]
            await asyncio.gather(*(follow(svc.url, f"v{i}", 5, sinks[i]) for i in range(2)))
            return before, sinks

    before, sinks = asyncio.run(main())
    assert before == 0
    assert all(s[0][0].tick == 0 and s[0][0].kind == "keyframe" for s in sinks)      # both saw the very first tick


def test_after_a_resume_cell_viewers_are_exact(tmp_path):
    """A service resumed from a checkpoint does not know its smoothing restart: the cell encoder serves a keyframe only
    once the whole window (spread snapshots included) lies after the resume, and it is exact."""
    scene = replace(small_scene(tick_hz=50.0), smoothing=Smoothing(1, 2, SmoothingKernel.BOX, 3))
    truth = offline_atlases(scene, 140)

    async def main():
        async with WeatherService(scene, port=0, max_ticks=37, checkpoint_dir=str(tmp_path), checkpoint_every=1000) as svc:
            await svc.finished.wait()
        async with WeatherService(scene, port=0, max_ticks=90, checkpoint_dir=str(tmp_path)) as svc:
            assert svc.core.restart_tick is None
            sink = []
            await follow(svc.url, "resumed", 120, sink, CELLS)
            return sink

    sink = asyncio.run(main())
    assert sink[0][0].kind == "keyframe" and sink[0][0].tick > 37
    assert all(u.codec == "cells" and u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a in sink)
