"""The service over localhost: many viewers, late joiners, a stalled viewer, hostile input, run-time changes."""

from __future__ import annotations

import asyncio
import contextlib
import os
from dataclasses import replace

import numpy as np
import psutil
import pytest
import websockets
from websockets.asyncio.client import connect

from flatcloud.client.session import ServerRefused, StreamViewer
from flatcloud.proto import messages
from flatcloud.proto.delta import atlas_hash
from flatcloud.server.sim.scene import Effect, Ellipsoid, SceneError
from flatcloud.server.sim.sampling import trilinear
from flatcloud.proto.limits import WRITE_LIMIT_BYTES
from flatcloud.server.serve.service import WeatherService
from helpers import ROOT, BareViewer, offline_atlases, small_scene, wait_for


async def follow(url, name, until, sink, keep_atlas=True, **kw):
    viewer = StreamViewer(url, name, reconnect=False, **kw)
    async with contextlib.aclosing(viewer.updates()) as stream:
        async for u in stream:
            sink.append((u, viewer.replica.atlas.copy() if keep_atlas else None))
            if u.tick >= until:
                break
    return viewer


def test_four_viewers_stay_byte_identical_for_120_ticks():
    scene = small_scene()
    truth = offline_atlases(scene, 130)

    async def main():
        async with WeatherService(scene, port=0, max_ticks=130) as svc:
            sinks = [[] for _ in range(4)]
            viewers = await asyncio.gather(*(follow(svc.url, f"v{i}", 120, sinks[i]) for i in range(4)))
            return svc.encoder.stats, svc.stats.ticks, sinks, viewers

    enc, ticks, sinks, viewers = asyncio.run(main())
    for sink in sinks:
        assert sink[0][0].kind == "keyframe" and all(u.kind == "delta" for u, _ in sink[1:])
        assert sink[-1][0].tick >= 120
        for u, atlas in sink:
            assert u.hash_ok
            assert np.array_equal(atlas, truth[u.tick]), f"replica differs from the offline run at tick {u.tick}"
        assert len(sink) >= 100
    # encoded once per tick, not once per viewer
    assert enc.deltas <= ticks + 4 and enc.keyframes <= 4


def test_a_viewer_joining_at_tick_50_converges_at_once():
    scene = small_scene()
    truth = offline_atlases(scene, 90)

    async def main():
        async with WeatherService(scene, port=0, max_ticks=90) as svc:
            await wait_for(lambda: svc.tick >= 50)
            sink = []
            await follow(svc.url, "late", svc.tick + 10, sink)
            return sink

    sink = asyncio.run(main())
    first, atlas = sink[0]
    assert first.kind == "keyframe" and first.tick >= 50 and first.hash_ok
    assert np.array_equal(atlas, truth[first.tick])
    assert all(u.hash_ok and np.array_equal(a, truth[u.tick]) for u, a in sink)


def test_stalled_viewer_neither_delays_others_nor_grows_memory_and_catches_up():
    # a noisy 128x128x32 scene: each delta is hundreds of KB, so a viewer that stops reading blocks quickly
    noisy = Ellipsoid((63.5, 63.5, 15.5), (200.0, 200.0, 100.0), 0.3, 0.5, 0.5)
    scene = small_scene(tick_hz=20.0, size=(128, 128, 32), ellipsoids=(noisy,))
    proc = psutil.Process(os.getpid())

    async def main():
        async with WeatherService(scene, port=0) as svc:
            await wait_for(lambda: svc.tick > svc.encoder.capacity + 2)    # the atlas ring is full: its memory is counted
            async with BareViewer(svc.url, "stalled", rcvbuf=4096) as stalled:
                await stalled.read_one()                       # welcome
                await stalled.read_one()                       # keyframe
                others = [[] for _ in range(2)]
                tasks = [asyncio.create_task(follow(svc.url, f"ok{i}", 10**9, others[i], keep_atlas=False)) for i in range(2)]
                await wait_for(lambda: all(len(o) > 3 for o in others))
                server_side = next(v for v in svc.viewers if v.name == "stalled")
                rss0, tick0, seen0 = proc.memory_info().rss, svc.tick, [len(o) for o in others]
                buffered = []
                for _ in range(50):                            # 5 s without reading
                    await asyncio.sleep(0.1)
                    buffered.append(server_side.ws.transport.get_write_buffer_size())
                ticks_during, seen = svc.tick - tick0, [len(o) - s for o, s in zip(others, seen0)]
                rss_growth = proc.memory_info().rss - rss0
                stuck_baseline = server_side.baseline
                # resume: drain until the replica reaches the server's tick
                while stalled.replica.tick is None or stalled.replica.tick < svc.tick - 2:
                    await stalled.read_one()
                caught_up = (stalled.replica.tick, stalled.replica.valid,
                             np.array_equal(stalled.replica.atlas, svc.encoder.atlas(stalled.replica.tick)))
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                return (ticks_during, seen, max(buffered), rss_growth, stuck_baseline, tick0, caught_up, server_side,
                        stalled.applied, others)

    ticks_during, seen, max_buffered, rss_growth, stuck, tick0, caught_up, viewer, applied, others = asyncio.run(main())
    assert ticks_during >= 50, f"the tick loop slowed down: {ticks_during} ticks in 5 s at 20 Hz"
    assert all(s >= 0.5 * ticks_during for s in seen), f"other viewers were held back: {seen} of {ticks_during}"
    assert all(u.hash_ok for o in others for u, _ in o)
    frame_bound = 2 * scene.layout.shape[0] * scene.layout.shape[1]
    assert max_buffered <= WRITE_LIMIT_BYTES + frame_bound, f"write buffer grew to {max_buffered} B"
    assert rss_growth < 64 << 20, f"server memory grew by {rss_growth >> 20} MiB during the stall"
    assert stuck is not None and stuck < tick0 + ticks_during - 10    # it really was stalled
    tick, valid, exact = caught_up
    assert valid and exact and all(ok for _, ok in applied)
    assert viewer.skipped > 0 and viewer.keyframes_sent >= 2          # skipped ticks, then a keyframe (fell out of the ring)


HOSTILE = [
    b"", b"\x00", b"garbage" * 10, messages.encode(messages.Hello(7, "", "future")), messages.encode(messages.KeyframeRequest("early")),
    messages.encode(messages.Keyframe(1, b"x", b"h" * 16)), messages.encode(messages.Hello())[:-3], b"\xff" * 5000,
]


def test_hostile_connections_are_closed_while_a_good_viewer_stays_in_sync():
    scene = small_scene()

    async def hostile(url, n):
        data = HOSTILE[n % len(HOSTILE)]
        try:
            async with connect(url, compression=None, max_size=1 << 16, ping_interval=None, open_timeout=5) as ws:
                if n % 11 == 0:
                    await ws.send("text is not binary")
                else:
                    await ws.send(data)
                    if n % 3 == 0:
                        await ws.send(data)
                reply = await asyncio.wait_for(ws.recv(), 5)
                return messages.decode(reply)
        except websockets.ConnectionClosed:
            return "closed"

    async def main():
        async with WeatherService(scene, port=0, max_per_ip=64) as svc:
            sink = []
            good = asyncio.create_task(follow(svc.url, "good", 10**9, sink))
            replies = []
            for batch in range(10):
                replies += await asyncio.gather(*(hostile(svc.url, batch * 30 + i) for i in range(30)))
            late = []
            await follow(svc.url, "after", svc.tick + 3, late)
            good.cancel()
            await asyncio.gather(good, return_exceptions=True)
            return replies, sink, late, len(svc.viewers), svc.stats.rejections

    replies, sink, late, still_connected, rejections = asyncio.run(main())
    assert len(replies) == 300
    assert all(r == "closed" or isinstance(r, messages.Error) for r in replies)
    assert sum(isinstance(r, messages.Error) for r in replies) > 250 and rejections > 250
    assert sink and all(u.hash_ok for u, _ in sink) and len({u.tick for u, _ in sink}) == len(sink)
    assert late and late[0][0].hash_ok


def test_per_ip_and_global_limits_refuse_clearly():
    from flatcloud.proto.session import ViewerSession

    async def hold(url):
        ws = await connect(url, compression=None, ping_interval=None)
        with contextlib.suppress(websockets.ConnectionClosed):    # a refusal may close before our hello is out
            await ws.send(ViewerSession(viewer_name="holder").data_to_send()[0])
        first = messages.decode(await ws.recv())
        return ws, first

    async def main():
        async with WeatherService(small_scene(), port=0, max_per_ip=3, max_viewers=100) as svc:
            held = [await hold(svc.url) for _ in range(3)]
            ws, refused = await hold(svc.url)
            await ws.close()
            for w, _ in held:
                await w.close()
        async with WeatherService(small_scene(), port=0, max_per_ip=10, max_viewers=2) as svc:
            held2 = [await hold(svc.url) for _ in range(2)]
            ws, full = await hold(svc.url)
            await ws.close()
            for w, _ in held2:
                await w.close()
        return [f for _, f in held], refused, full

    held, refused, full = asyncio.run(main())
    assert all(isinstance(f, messages.Welcome) for f in held)
    assert refused == messages.Error(messages.ErrorCode.SERVER_FULL, "too many connections from 127.0.0.1 (limit 3)")
    assert full == messages.Error(messages.ErrorCode.SERVER_FULL, "server is full (2 viewers)")


def test_wrong_token_gets_an_error_and_no_weather_state():
    async def main():
        async with WeatherService(small_scene(), port=0, token="s3cret") as svc:
            with pytest.raises(ServerRefused) as info:
                await follow(svc.url, "intruder", 10, [], token="guess")
            async with BareViewer(svc.url, "raw") as raw:
                raw.session = type(raw.session)(token="guess")
                await raw.ws.send(raw.session.data_to_send()[0])
                frames = []
                with contextlib.suppress(websockets.ConnectionClosed):
                    while True:
                        frames.append(messages.decode(await raw.ws.recv()))
            ok = []
            await follow(svc.url, "friend", 2, ok, token="s3cret")
            return info.value, frames, ok

    refused, frames, ok = asyncio.run(main())
    assert refused.code is messages.ErrorCode.UNAUTHORIZED
    assert [type(f) for f in frames] in ([messages.Welcome, messages.Error], [messages.Error])
    assert not any(isinstance(f, (messages.Keyframe, messages.Delta, messages.Welcome)) for f in frames)
    assert ok and ok[-1][0].hash_ok


def test_graceful_stop_tells_viewers():
    async def main():
        svc = WeatherService(small_scene(), port=0)
        await svc.start()
        async with BareViewer(svc.url) as raw:
            await raw.read_one()
            await raw.read_one()
            await svc.stop()
            frames = []
            with contextlib.suppress(websockets.ConnectionClosed):
                while True:
                    frames.append(messages.decode(await raw.ws.recv()))
            return frames

    frames = asyncio.run(main())
    assert frames and frames[-1] == messages.Error(messages.ErrorCode.SHUTTING_DOWN, "server is shutting down")


def test_embedding_api_changes_reach_every_viewer():
    empty = small_scene(tick_hz=50.0)
    empty = replace(empty, ellipsoids=(), p_hum=0.0, p_act=0.0, effects=frozenset(Effect) - {Effect.WIND})

    async def main():
        async with WeatherService(empty, port=0) as svc:
            sinks = [[], []]
            viewers = [StreamViewer(svc.url, f"v{i}", reconnect=False) for i in range(2)]

            async def run(v, sink):
                async with contextlib.aclosing(v.updates()) as stream:
                    async for u in stream:
                        sink.append((u, v.replica.atlas.copy(), v.scene))

            tasks = [asyncio.create_task(run(v, s)) for v, s in zip(viewers, sinks)]
            await wait_for(lambda: all(s for s in sinks))
            assert all(not a.any() for s in sinks for _, a, _ in s)
            key = svc.add_ellipsoid((15.5, 11.5, 4), (8, 8, 3), p_ext=0.0, p_hum=0.5, p_act=0.2)
            with pytest.raises(SceneError, match=r"add_ellipsoid.center\[0\]: 100 is out of range; .*inside the grid"):
                svc.add_ellipsoid((100, 0, 0), (1, 1, 1), p_ext=0.0, p_hum=0.5, p_act=0.2)
            with pytest.raises(KeyError, match="no ellipsoid with id 99"):
                svc.move_ellipsoid(99, (1, 1, 1))
            await wait_for(lambda: all(s[-1][1].any() for s in sinks))
            inside = await svc.density_at([[15.5, 11.5, 4.0]])
            svc.move_ellipsoid(key, (5, 5, 4))
            svc.set_wind([2.0])
            svc.set_effects(["growth", "supply", "wind", "smoothing"])
            t_change = svc.tick
            await wait_for(lambda: all(s[-1][2].effects == ("growth", "smoothing", "supply", "wind") for s in sinks))
            svc.remove_ellipsoid(key)
            await wait_for(lambda: svc.tick > t_change + 5)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            return sinks, inside

    sinks, inside = asyncio.run(main())
    assert inside[0] > 0
    for sink in sinks:
        assert all(u.hash_ok for u, _, _ in sink)
    final = {u.tick: atlas_hash(a) for u, a, _ in sinks[0]}
    for u, a, _ in sinks[1]:
        if u.tick in final:
            assert final[u.tick] == atlas_hash(a)     # both viewers saw the same weather


def test_density_at_samples_the_current_tick():
    from flatcloud.server.sim.pipeline import Pipeline

    scene = small_scene()
    pts = np.array([[15.5, 11.5, 4.0], [3.25, 7.5, 2.0], [40.0, 0.0, 0.0], [31.0, 23.0, 11.0]])

    async def main():
        async with WeatherService(scene, port=0, max_ticks=25) as svc:
            await svc.finished.wait()
            return svc.tick, await svc.density_at(pts)

    tick, got = asyncio.run(main())
    offline = Pipeline(scene)
    offline.step(tick)
    assert tick == 25
    np.testing.assert_allclose(got, trilinear(offline.density(), pts))
    assert got[0] > 0 and got[2] == 0


def test_trilinear_sampling():
    vol = np.zeros((3, 4, 5))
    vol[1, 2, 3] = 1.0
    pts = np.array([[3, 2, 1], [3.5, 2, 1], [3, 2.25, 1.5], [-2, 0, 0], [3, 2, 10]])
    assert trilinear(vol, pts).tolist() == pytest.approx([1.0, 0.5, 0.75 * 0.5, 0.0, 0.0])


def test_readme_embedding_example_runs(capsys):

    readme = (ROOT / "docs" / "streaming.md").read_text()
    section = readme.split("### Embedding in a game backend", 1)[1]
    code = section.split("```python", 1)[1].split("```", 1)[0]
    exec(compile(code, "docs/streaming.md", "exec"), {"__name__": "readme_example"})
    out = capsys.readouterr().out
    assert "viewers connect to ws://127.0.0.1:" in out and "density where the players stand:" in out


def test_a_frame_just_over_the_client_limit_closes_only_that_connection():
    from flatcloud.proto import limits

    async def main():
        async with WeatherService(small_scene(), port=0) as svc:
            sink = []
            good = asyncio.create_task(follow(svc.url, "good", 10**9, sink, keep_atlas=False))
            await wait_for(lambda: len(sink) > 2)
            results = []
            for size in (limits.MAX_CLIENT_FRAME_BYTES, limits.MAX_CLIENT_FRAME_BYTES + 1):
                async with connect(svc.url, compression=None, ping_interval=None, max_size=None) as ws:
                    await ws.send(messages.encode(messages.Hello(viewer_name="big")))
                    await ws.recv()                                   # welcome
                    await ws.send(b"\x00" * size)
                    try:
                        while True:
                            msg = messages.decode(await asyncio.wait_for(ws.recv(), 5))
                            if isinstance(msg, messages.Error):
                                results.append(msg.code)
                                break
                    except websockets.ConnectionClosed as exc:
                        results.append(exc.rcvd.code if exc.rcvd else None)
            n = len(sink)
            await wait_for(lambda: len(sink) > n + 2)
            good.cancel()
            await asyncio.gather(good, return_exceptions=True)
            return results

    at_limit, over = asyncio.run(main())
    assert at_limit == messages.ErrorCode.BAD_FRAME      # read and refused by the decoder: zeros are no frame
    assert over == 1009                           # refused by the transport: message too big
