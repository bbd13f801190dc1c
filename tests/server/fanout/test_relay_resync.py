"""How a relay brings its viewers back: after a gap in its own stream, and for a cell viewer that stalls.

Relays run in this process (``RelayService``) so the test can drop the messages NATS delivers to one relay (what a
slow consumer loses) or keep a viewer from reading.  Every viewer checks each frame's atlas hash and its replica against
the offline simulation: a frame that did not apply would fail both (and a StreamViewer would ask for a keyframe).
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from helpers import BareViewer, offline_atlases, small_scene, wait_for

pytest.importorskip("nats")

from flatcloud.proto import messages  # noqa: E402
from flatcloud.server.fanout.nats_stream import NatsOptions  # noqa: E402
from flatcloud.server.fanout.relay import RelayService  # noqa: E402
from fanout_helpers import ATLAS, CELLS, WEATHER, follow, start_origin, stop_origin  # noqa: E402



def test_a_gap_in_a_relays_stream_is_filled_from_jetstream_without_waiting_for_a_keyframe(nats_server):
    """The relay loses three ticks of deltas (both codecs) as a slow consumer would.  It reads the retained keyframe and
    the deltas after it from JetStream at once, so its atlas and cell viewers get every tick, none skipped, each exact;
    a relay that waited for the origin's next keyframe (tick 80 here) would leave them a 30-tick hole."""
    keyframe_every, gap, until = 40, range(45, 48), 70
    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))
    truth = offline_atlases(scene, 400)

    async def main():
        svc, pub = await start_origin(scene, nats_server.url, keyframe_every=keyframe_every)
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
                await wait_for(lambda: r.ready and messages.Codec.CELLS in r.codecs and r.newest is not None and r.newest < gap[0] - 5, 30)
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


@pytest.mark.slow
def test_a_stalled_cell_viewer_through_a_relay_skips_to_a_keyframe_and_equals_the_offline_sim(nats_server):
    """A cell viewer with a tiny socket buffer stops reading on a noisy sky whose steps are tens of KB, for 30 ticks once
    the relay's socket to it is full:
    its latest-only mailbox at the relay drops the deltas it cannot take (no queue builds up), brings it back with a
    keyframe, and its replica equals the offline simulation at its tick; another cell viewer is not held back."""
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import Ellipsoid

    noisy = Ellipsoid((63.5, 63.5, 15.5), (200.0, 200.0, 100.0), 0.3, 0.5, 0.5)
    scene = small_scene(tick_hz=20.0, size=(128, 128, 32), ellipsoids=(noisy,))

    async def main():
        svc, pub = await start_origin(scene, nats_server.url, keyframe_every=10)
        try:
            async with RelayService(NatsOptions((nats_server.url,)), WEATHER, port=0) as r:
                await wait_for(lambda: r.ready and messages.Codec.CELLS in r.codecs and r.newest is not None, 30)
                async with BareViewer(r.url, "stalled", rcvbuf=4096, codecs=CELLS) as stalled:
                    while stalled.replica is None or stalled.replica.tick is None:
                        await stalled.read_one()
                    other: list = []
                    task = asyncio.create_task(follow(r.url, "other", 10**9, other, CELLS))
                    await wait_for(lambda: len(other) > 2, 60)
                    relay_side = next(v for v in r.viewers if v.name == "stalled")
                    cells, buffered = r.rings[messages.Codec.CELLS], []

                    def blocked(ticks):                         # the kernel's buffers are full, then ``ticks`` more ticks
                        buffered.append(relay_side.ws.transport.get_write_buffer_size())
                        return buffered[-1] > 0 if ticks is None else cells.newest > ticks

                    await wait_for(lambda: blocked(None), 60)  # it reads nothing from here on
                    tick0, seen0 = cells.newest, len(other)
                    await wait_for(lambda: blocked(tick0 + 30), 60)
                    ticks_during, seen = cells.newest - tick0, len(other) - seen0
                    stuck = relay_side.baseline
                    # (newest is None for a moment if a frame the loaded origin failed to publish broke the chain)
                    while r.rings[messages.Codec.CELLS].newest is None or stalled.replica.tick < r.rings[messages.Codec.CELLS].newest - 2:
                        await stalled.read_one()
                    task.cancel()
                    await asyncio.gather(task, return_exceptions=True)
                    return stalled, relay_side, (tick0, ticks_during, seen, stuck, max(buffered)), other
        finally:
            await stop_origin(svc, pub)

    stalled, relay_side, (tick0, ticks_during, seen, stuck, max_buffered), other = asyncio.run(main())
    assert ticks_during >= 30 and stuck < tick0 + ticks_during - 10          # it really stalled while the stream went on
    assert seen >= ticks_during // 2, f"the other viewer was held back: {seen} frames in {ticks_during} ticks"
    from flatcloud.proto.limits import WRITE_LIMIT_BYTES

    assert max_buffered <= WRITE_LIMIT_BYTES + 2 * scene.layout.shape[0] * scene.layout.shape[1]   # no queue of frames
    assert relay_side.skipped > 0 and relay_side.keyframes_sent >= 2          # deltas dropped, back with a keyframe
    after = [(k, t) for k, _, t in stalled.frames if t > stuck + 1]       # stuck + 1: the frame its sender was blocked on
    assert after and after[0][0] == "keyframe" and after[0][1] > stuck + 10, stalled.frames[-40:]
    assert all(ok for _, ok in stalled.applied) and all(u.hash_ok for u, _ in other)
    p = Pipeline(scene)
    for _ in range(stalled.replica.tick):
        p.step()
    assert np.array_equal(stalled.replica.atlas, p.atlas()), f"replica differs from the offline sim at tick {stalled.replica.tick}"
