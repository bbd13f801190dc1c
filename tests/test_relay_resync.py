"""How a relay brings its viewers back: after a gap in its own stream, and for a cell viewer that stalls.

Relays run in this process (``RelayService``) so the test can drop the messages NATS delivers to one relay (what a
slow consumer loses) or keep a viewer from reading.  Every viewer checks each frame's atlas hash and its replica against
the offline simulation: a frame that did not apply would fail both (and a StreamViewer would ask for a keyframe).
"""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest

from helpers import BareViewer, offline_atlases, small_scene, wait_for

pytest.importorskip("nats")

from flatcloud.client.session import StreamViewer  # noqa: E402
from flatcloud.proto import messages as m  # noqa: E402
from flatcloud.server.publisher import FramePublisher, NatsOptions  # noqa: E402
from flatcloud.server.relay import RelayService  # noqa: E402
from flatcloud.server.service import WeatherService  # noqa: E402
from test_relay import WEATHER, nats_server, stop_origin  # noqa: E402,F401  (the fixture, too)

CELLS, ATLAS = (m.Codec.CELLS,), (m.Codec.ATLAS,)


async def origin(scene, nats_url, keyframe_every):
    svc = WeatherService(scene, port=0)
    await svc.start()
    pub = FramePublisher(svc, NatsOptions((nats_url,)), WEATHER, keyframe_every=keyframe_every)
    await pub.start()
    svc.frame_sinks.append(pub)
    return svc, pub


async def follow(url, name, until, sink, codecs):
    viewer = StreamViewer(url, name, reconnect=False, codecs=codecs)
    async with contextlib.aclosing(viewer.updates()) as stream:
        async for u in stream:
            sink.append((u, viewer.replica.atlas.copy()))
            if u.tick >= until:
                break
    return viewer


def test_a_gap_in_a_relays_stream_is_filled_from_jetstream_without_waiting_for_a_keyframe(nats_server):
    """The relay loses three ticks of deltas (both codecs) as a slow consumer would.  It reads the retained keyframe and
    the deltas after it from JetStream at once, so its atlas and cell viewers get every tick, none skipped, each exact;
    a relay that waited for the origin's next keyframe (tick 80 here) would leave them a 30-tick hole."""
    keyframe_every, gap, until = 40, range(45, 48), 70
    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))
    truth = offline_atlases(scene, 400)

    async def main():
        svc, pub = await origin(scene, nats_server.url, keyframe_every)
        try:
            r = RelayService(NatsOptions((nats_server.url,)), WEATHER, port=0)
            deliver, lost = r._on_msg, []

            async def lossy(msg):             # NATS drops this relay's messages of the gap's ticks
                tick = int((msg.headers or {}).get("Flatcloud-Tick", -1))
                if tick in gap and ".delta." in msg.subject:
                    lost.append(msg.subject)
                    return
                await deliver(msg)

            r._on_msg = lossy                 # before start(): the subscription's callback
            async with r:
                await wait_for(lambda: m.Codec.CELLS in r.codecs and r.newest is not None and r.newest < gap[0] - 5, 30)
                sinks = [[], []]
                viewers = await asyncio.wait_for(asyncio.gather(follow(r.url, "cells", until, sinks[0], CELLS),
                                                                follow(r.url, "atlas", until, sinks[1], ATLAS)), 120)
                return sinks, viewers, lost, r.relay_stats
        finally:
            await stop_origin(svc, pub)

    sinks, viewers, lost, stats = asyncio.run(main())
    assert len(lost) == 2 * len(gap) and stats.gaps >= 1 and stats.recoveries >= 2   # a chain broke: read again
    for sink, codec, viewer in zip(sinks, ("cells", "atlas"), viewers):
        assert all(u.codec == codec and u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a in sink), codec
        ticks = [u.tick for u, _ in sink]
        assert ticks[0] < gap[0] and ticks[-1] >= until
        after = ticks[next(i for i, t in enumerate(ticks) if t >= gap[0] - 1):]
        assert after == list(range(after[0], after[-1] + 1)), f"{codec}: ticks skipped after the gap: {after}"
        assert viewer.resyncs == 0
