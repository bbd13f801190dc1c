"""A meta whose publish fails at a weather change: no viewer through a relay is sent a frame with the weather before.

The origin's JetStream client is wrapped so that the first publish of each meta subject (atlas and cells flavours)
carrying the new weather fails, as a timed-out publish would; the frames of that tick still go out.  Relays must
hold them until the meta republished with the origin's next keyframe, so every replica equals the offline run with
that change and every frame came after the SceneUpdate of its own weather.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from helpers import small_scene, wait_for

pytest.importorskip("nats")

from flatcloud.proto import messages  # noqa: E402
from flatcloud.server.sim.pipeline import Pipeline  # noqa: E402
from fanout_helpers import ATLAS, CELLS, WEATHER, relay, start_origin, stop_origin  # noqa: E402


def failing_meta_publishes(pub, old_summaries):
    """Make the first publish of each meta subject with a summary not in ``old_summaries`` fail; returns what failed."""
    from nats.errors import TimeoutError as NatsTimeout

    publish, failed = pub._js.publish, []

    async def flaky(subj, data, *args, **kw):
        if subj.endswith(".meta") and subj not in failed and messages.decode(data).scene not in old_summaries:
            failed.append(subj)
            raise NatsTimeout
        return await publish(subj, data, *args, **kw)

    pub._js.publish = flaky
    return failed


async def watch(url, name, codecs, sink):
    from flatcloud.client.session import StreamViewer

    viewer = StreamViewer(url, name, reconnect=False, codecs=codecs)
    async for u in viewer.updates():
        assert viewer.resyncs == 0, f"{name}: a frame did not apply (hash mismatch): asked for a keyframe"
        sink.append((u, viewer.replica.atlas.copy(), viewer.scene))


def offline_with_change(scene, changed, at, ticks):
    """The offline run with the weather ``changed`` from tick ``at`` on (the origin's order: set_scene, then step)."""
    p = Pipeline(scene)
    out = {0: p.atlas()}
    for t in range(1, ticks + 1):
        if t == at:
            p.set_scene(changed)
        p.step()
        out[t] = p.atlas()
    return out


def test_a_failed_meta_publish_at_a_weather_change_pairs_no_frame_with_the_weather_before(nats_server):
    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))

    async def main():
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            async with relay(nats_server.url) as r:
                await wait_for(lambda: r.ready and messages.Codec.CELLS in r.codecs, 30)
                sinks = [[], []]
                tasks = [asyncio.create_task(watch(r.url, "cells", CELLS, sinks[0])),
                         asyncio.create_task(watch(r.url, "atlas", ATLAS, sinks[1]))]
                await wait_for(lambda: all(len(s) > 2 for s in sinks), 60)
                failed = failing_meta_publishes(pub, {svc.summary(), svc.summary(cells=True)})
                # no vapour supply from the next tick: both flavours' summaries change (the effects), and the cell step
                svc.set_effects([e.value for e in svc.scene.effects if e.value != "supply"])
                await wait_for(lambda: len(svc.core.timeline()) > 1, 30)
                at = svc.core.timeline()[-1][0]
                late = []                       # a viewer that joins after the change, from the retained keyframe
                await wait_for(lambda: all(s and s[-1][0].tick > at + 6 for s in sinks), 60)
                tasks.append(asyncio.create_task(watch(r.url, "late", CELLS, late)))
                await wait_for(lambda: late and late[-1][0].tick > at + 10, 60)
                for task in tasks:
                    task.cancel()
                for failure in await asyncio.gather(*tasks, return_exceptions=True):
                    assert isinstance(failure, asyncio.CancelledError), failure
                summaries = {t: (svc.summary(s), svc.summary(s, cells=True)) for t, s in svc.core.timeline()}
                return sinks + [late], failed, at, svc.core.timeline()[-1][1], summaries, pub.stats
        finally:
            await stop_origin(svc, pub)

    (cells, atlas, late), failed, at, changed, summaries, stats = asyncio.run(main())
    assert sorted(failed) == [f"flatcloud.{WEATHER}.cells.meta", f"flatcloud.{WEATHER}.meta"] and stats.failures == 2
    newest = max(u.tick for u, _, _ in cells + atlas + late)
    truth = offline_with_change(scene, changed, at, newest)
    weathers = sorted(summaries)

    def weather(tick, codec):
        first = max(t for t in weathers if t <= tick)
        return summaries[first][codec == "cells"]

    for sink, codec in ((cells, "cells"), (atlas, "atlas"), (late, "cells")):
        assert sink and all(u.codec == codec for u, _, _ in sink)
        assert all(u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a, _ in sink), codec
        assert all(scene == weather(u.tick, codec) for u, _, scene in sink), f"a {codec} frame with the wrong weather"
        assert any(u.tick >= at for u, _, _ in sink)
    assert cells[0][0].tick < at and atlas[0][0].tick < at                       # they followed across the change


def test_a_relay_too_slow_for_its_subscription_loses_real_messages_and_no_viewer_gets_a_wrong_frame(nats_server):
    """nats-py's pending limit set tiny and the relay's message handler stalled now and then: nats-py really drops
    messages (slow-consumer reports), a weather change among them; every viewer still equals the offline run with the
    change, is told each frame's own weather, and never fails a hash."""
    from flatcloud.server.fanout.nats_stream import NatsOptions
    from flatcloud.server.fanout.relay import RelayService

    scene = small_scene(tick_hz=20.0, size=(16, 12, 6))

    async def main():
        svc, pub = await start_origin(scene, nats_server.url)
        r = RelayService(NatsOptions((nats_server.url,)), WEATHER, port=0, pending_msgs_limit=3)
        handle, seen = r._on_msg, [0]

        async def stalling(msg):            # the subscription's callback: every 15th message holds it up 0.4 s
            seen[0] += 1
            if seen[0] % 15 == 0:
                await asyncio.sleep(0.4)
            await handle(msg)

        r._on_msg = stalling
        try:
            async with r:
                await wait_for(lambda: r.ready and messages.Codec.CELLS in r.codecs, 30)
                sinks = [[], []]
                tasks = [asyncio.create_task(watch(r.url, "cells", CELLS, sinks[0])),
                         asyncio.create_task(watch(r.url, "atlas", ATLAS, sinks[1]))]
                await wait_for(lambda: all(len(s) > 2 for s in sinks), 60)
                await wait_for(lambda: r.relay_stats.slow_consumer > 0, 60)
                svc.set_effects([e.value for e in svc.scene.effects if e.value != "supply"])
                await wait_for(lambda: len(svc.core.timeline()) > 1, 30)
                at = svc.core.timeline()[-1][0]
                await wait_for(lambda: r.relay_stats.slow_consumer > 10, 60)
                await wait_for(lambda: all(s and s[-1][0].tick > at + 20 for s in sinks), 60)
                for task in tasks:
                    task.cancel()
                for failure in await asyncio.gather(*tasks, return_exceptions=True):
                    assert isinstance(failure, asyncio.CancelledError), failure
                summaries = {t: (svc.summary(s), svc.summary(s, cells=True)) for t, s in svc.core.timeline()}
                return sinks, at, svc.core.timeline()[-1][1], summaries, r.relay_stats
        finally:
            await stop_origin(svc, pub)

    (cells, atlas), at, changed, summaries, stats = asyncio.run(main())
    assert stats.slow_consumer > 10 and stats.gaps > 0 and stats.recoveries > 1
    truth = offline_with_change(scene, changed, at, max(u.tick for u, _, _ in cells + atlas))
    weathers = sorted(summaries)
    for sink, codec in ((cells, "cells"), (atlas, "atlas")):
        assert all(u.codec == codec and u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a, _ in sink), codec
        for u, _, scene in sink:
            assert scene == summaries[max(t for t in weathers if t <= u.tick)][codec == "cells"], (codec, u.tick)
        assert sink[0][0].tick < at < sink[-1][0].tick
