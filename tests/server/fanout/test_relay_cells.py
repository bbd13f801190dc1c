"""Both codecs through relays: the origin publishes its cell frames to NATS next to the atlas frames, relays forward them.

Relays run in this process (``RelayService``) to keep the tests fast; tests/server/fanout/test_relay.py runs them as processes.
Every cell viewer checks each frame's atlas hash against its own replica (the relay forwarded the origin's bytes)
and its replica against the offline simulation or an atlas viewer.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from websockets.asyncio.client import connect

from helpers import offline_atlases, small_scene, wait_for

pytest.importorskip("nats")

from flatcloud.proto import messages  # noqa: E402
from flatcloud.proto.delta import atlas_hash  # noqa: E402
from flatcloud.server.fanout.nats_stream import NatsOptions  # noqa: E402
from fanout_helpers import ATLAS, BOTH, CELLS, WEATHER, follow, relay, start_origin, stop_origin  # noqa: E402



async def v1(url, until):
    """A protocol v1 viewer: a Hello without codecs; returns every message it was sent."""
    frames = []
    async with connect(url, compression=None, max_size=None, ping_interval=None) as ws:
        await ws.send(messages.encode(messages.Hello(1, "", "v1")))
        while True:
            data = await ws.recv()
            frames.append(data)
            msg = messages.decode(data)
            if isinstance(msg, (messages.Keyframe, messages.Delta)) and msg.tick >= until:
                return frames


def test_cell_viewers_and_a_mixed_room_through_relays_equal_the_offline_sim(nats_server):
    """Two relays: cell viewers (one late), atlas viewers and a v1 viewer, every frame equal to the offline run."""
    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))
    truth = offline_atlases(scene, 200)
    until = 25

    async def main():
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            async with relay(nats_server.url) as r1, relay(nats_server.url) as r2:
                await wait_for(lambda: all(r.ready and messages.Codec.CELLS in r.codecs for r in (r1, r2)), 30)
                sinks = [[] for _ in range(5)]
                early = [follow(r1.url, "cells-a", until, sinks[0], CELLS), follow(r2.url, "cells-b", until, sinks[1]),
                         follow(r1.url, "atlas-a", until, sinks[2], ATLAS), follow(r2.url, "atlas-b", until, sinks[3], ATLAS)]
                tasks = [asyncio.create_task(c) for c in (*early, v1(r1.url, until))]
                await wait_for(lambda: svc.tick > 7, 60)            # past a keyframe after tick 0: the late one joins from it
                tasks.append(asyncio.create_task(follow(r2.url, "cells-late", until, sinks[4], CELLS)))
                *_, raw, _late = await asyncio.wait_for(asyncio.gather(*tasks), 120)
                return sinks, raw, svc.summary(), pub.stats
        finally:
            await stop_origin(svc, pub)

    sinks, raw, summary, published = asyncio.run(main())
    for sink, codec in zip(sinks, ("cells", "cells", "atlas", "atlas", "cells")):
        assert sink and all(u.codec == codec for u, _ in sink)
        assert all(u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a in sink), codec
        assert sink[-1][0].tick >= until and sum(u.kind == "keyframe" for u, _ in sink) == 1   # never resynced
    assert sinks[4][0][0].tick > 0                                  # the late cell viewer started from a retained keyframe
    welcome = messages.decode(raw[0])                                      # v1: today's Welcome, byte for byte, and atlas frames
    assert raw[0] == messages.encode(messages.Welcome(summary, welcome.epoch, welcome.server))
    assert welcome.codec is messages.Codec.UNSPECIFIED and welcome.scene.cells is None
    frames = [messages.decode(d) for d in raw[1:]]
    assert all(isinstance(f, (messages.Keyframe, messages.Delta)) and atlas_hash(truth[f.tick]) == f.atlas_hash for f in frames)
    assert {"atlas", "cells"} <= set(published.codec_bytes)
    assert published.codec_bytes["cells"] < published.codec_bytes["atlas"]


def test_weather_changes_mid_stream_through_a_relay_stay_exact_for_cell_viewers(nats_server):
    """Wind, effects and smoothing changed at the origin while a cell viewer and an atlas viewer follow through a relay:
    the cell viewer never fails its hash and never resyncs, and shows the atlas viewer's atlas at every common tick."""
    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))

    async def main():
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            async with relay(nats_server.url) as r:
                await wait_for(lambda: r.ready and messages.Codec.CELLS in r.codecs, 30)
                sinks = [[], []]
                tasks = [asyncio.create_task(follow(r.url, "cells", 10**9, sinks[0], CELLS)),
                         asyncio.create_task(follow(r.url, "atlas", 10**9, sinks[1], ATLAS))]
                await wait_for(lambda: all(len(s) > 2 for s in sinks), 60)
                for change in (lambda: svc.set_wind([2.0, -0.5, 1 / 3]),
                               lambda: svc.set_smoothing(radius=2, frames=3, kernel="gaussian", spread=2),
                               lambda: svc.set_effects(["growth", "extinction", "supply", "wind"]),
                               lambda: svc.set_smoothing(radius=0, frames=1, kernel="box", spread=1)):
                    change()
                    t = svc.tick
                    await wait_for(lambda: all(s and s[-1][0].tick > t + 3 for s in sinks), 60)
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                return sinks
        finally:
            await stop_origin(svc, pub)

    cells, atlas = asyncio.run(main())
    assert all(u.codec == "cells" for u, _ in cells)
    assert all(u.hash_ok for u, _ in cells + atlas)
    assert sum(u.kind == "keyframe" for u, _ in cells) == 1          # followed every change without a resync
    by_tick = {u.tick: a for u, a in atlas}
    common = [(u, a) for u, a in cells if u.tick in by_tick]
    assert len(common) > 10 and all(np.array_equal(a, by_tick[u.tick]) for u, a in common)


def test_an_origin_without_the_cell_codec_gives_relay_viewers_the_atlas_codec(nats_server):
    """``serve --codecs atlas``: nothing is published on cells.*, and a relay offers (and picks) the atlas codec only."""
    from flatcloud.server.fanout.publisher import FramePublisher
    from flatcloud.server.serve.service import WeatherService

    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))
    truth = offline_atlases(scene, 400)

    async def main():
        svc = WeatherService(scene, port=0, codecs=ATLAS)
        await svc.start()
        pub = FramePublisher(svc, NatsOptions((nats_server.url,)), WEATHER, keyframe_every=5)
        await pub.start()
        svc.frame_sinks.append(pub)
        try:
            async with relay(nats_server.url) as r:
                await wait_for(lambda: r.ready, 30)
                sink: list = []
                await asyncio.wait_for(follow(r.url, "both", svc.tick + 5, sink, BOTH), 60)
                return sink, r.codecs, pub.stats
        finally:
            await stop_origin(svc, pub)

    sink, offered, published = asyncio.run(main())
    assert offered == ATLAS and "cells" not in published.codec_bytes
    assert sink and all(u.codec == "atlas" and u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a in sink)
