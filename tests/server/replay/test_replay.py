"""``flatcloud replay``: a recording served to cell, atlas and v1 viewers equals the live run at every tick; late
joiners, --from, loops and segments keep the hash chain; a tampered frame is never served; no OpenCL is needed."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from flatcloud.client.session import StreamViewer
from flatcloud.proto import messages
from flatcloud.recording.format import Reader, RecordingError
from flatcloud.server.replay.service import ReplayService
from helpers import NO_PYOPENCL, BareViewer, wait_for

CELLS, ATLAS, V1 = (messages.Codec.CELLS,), (messages.Codec.ATLAS,), ()


async def follow(url, codecs, count, reconnect=False, until=None, token=""):
    """The first ``count`` updates a viewer of ``codecs`` applies (or those up to tick ``until``): (tick, kind, hash_ok,
    atlas), and the viewer."""
    viewer = StreamViewer(url, "t", token, reconnect=reconnect, codecs=codecs)
    got = []
    async with contextlib.aclosing(viewer.updates()) as stream:
        async for u in stream:
            got.append((u.tick, u.kind, u.hash_ok, viewer.replica.atlas.copy()))
            if len(got) >= count or (until is not None and u.tick >= until):
                break
    return got, viewer


def replay(path, **kw):
    return ReplayService(path, port=0, **kw)


@pytest.mark.parametrize("codecs", [CELLS, ATLAS, V1], ids=["cells", "atlas", "v1"])
def test_a_cell_recording_replays_the_live_run_tick_for_tick(cell_recording, truth, codecs):
    async def main():
        async with replay(cell_recording, speed=4.0) as svc:
            got, viewer = await follow(svc.url, codecs, 40)
            return got, viewer.welcome
    got, welcome = asyncio.run(main())
    assert welcome.codec is (codecs[0] if codecs else messages.Codec.UNSPECIFIED)
    assert (welcome.scene.cells is not None) == (codecs == CELLS)      # v1 and atlas viewers get v1's summary
    ticks = [t for t, *_ in got]
    assert ticks == list(range(ticks[0], ticks[0] + 40))               # one frame a tick: the chain holds
    for tick, kind, ok, atlas in got:
        assert ok and np.array_equal(atlas, truth[tick]), f"tick {tick} ({kind})"


def test_an_atlas_recording_replays_for_atlas_viewers(atlas_recording, truth):
    async def main():
        async with replay(atlas_recording, speed=4.0) as svc:
            assert svc.codecs == (messages.Codec.ATLAS,)
            got, viewer = await follow(svc.url, (messages.Codec.CELLS, messages.Codec.ATLAS), 30)
            return got, viewer.welcome
    got, welcome = asyncio.run(main())
    assert welcome.codec is messages.Codec.ATLAS                          # no cells in the file: the atlas codec only
    for tick, kind, ok, atlas in got:
        assert ok and np.array_equal(atlas, truth[tick])


def test_late_joiners_start_at_a_seek_point_and_from_starts_mid_recording(cell_recording, truth):
    async def main():
        async with replay(cell_recording, speed=2.0) as svc:
            start = svc.newest
            await wait_for(lambda: svc.newest >= start + 50)
            late, _ = await follow(svc.url, CELLS, 5)
        async with replay(cell_recording, speed=2.0, from_tick=start + 45) as svc2:
            assert svc2.newest == start + 45                             # run up to it before the first viewer
            mid, _ = await follow(svc2.url, ATLAS, 8)
        return start, late, mid
    start, late, mid = asyncio.run(main())
    assert late[0][1] == "keyframe" and late[0][0] >= start + 40          # the seek point of tick start + 40 (every 20)
    # the nearest keyframe (a seek point's, at or before the tick), then the deltas up to it
    assert mid[0][1] == "keyframe" and start + 40 <= mid[0][0] <= start + 45 and mid[-1][0] >= start + 45
    for got in (late, mid):
        for tick, kind, ok, atlas in got:
            assert ok and np.array_equal(atlas, truth[tick])


def test_a_loop_is_a_new_epoch_and_viewers_resync_from_a_keyframe(cell_recording, truth):
    async def main():
        async with replay(cell_recording, speed=8.0, loop=True) as svc:
            got, viewer = await follow(svc.url, CELLS, 130, reconnect=True)
            return got, viewer, svc.loops
    got, viewer, loops = asyncio.run(main())
    assert loops >= 1 and viewer.reconnects >= 1
    ticks = [t for t, *_ in got]
    back = [i for i in range(1, len(ticks)) if ticks[i] < ticks[i - 1]]
    assert back and got[back[0]][1] == "keyframe"                        # after the loop: the start again, a keyframe
    assert viewer.resyncs == 0
    for tick, kind, ok, atlas in got:
        assert ok and np.array_equal(atlas, truth[tick])


def test_the_end_of_a_recording_holds_its_last_tick(cell_recording):
    async def main():
        async with replay(cell_recording, speed=50.0) as svc:
            await wait_for(lambda: svc.ended, timeout=20)
            last = svc.newest
            got, _ = await asyncio.wait_for(follow(svc.url, ATLAS, 25, until=last), 20)   # the last key (every 20), the deltas after it
            return last, got
    last, got = asyncio.run(main())
    ticks = [t for t, *_ in got]
    assert got[0][1] == "keyframe" and ticks[-1] == last and len(ticks) <= 21 and all(ok for _, _, ok, _ in got)


def test_a_weather_change_is_refused_as_read_only(cell_recording):
    async def main():
        async with replay(cell_recording) as svc:
            async with BareViewer(svc.url, codecs=CELLS) as v:
                await v.read_one()
                v.session.change_weather("any", 7, json.dumps({"wind": [1]}))
                for data in v.session.data_to_send():
                    await v.ws.send(data)
                while True:
                    msg = messages.decode(await v.read_one())
                    if isinstance(msg, messages.ChangeResult):
                        return msg
    result = asyncio.run(main())
    assert result.request_id == 7 and not result.ok and "read-only" in result.message


def test_a_tampered_frame_is_never_served(tmp_path, cell_recording, truth):
    """A recording whose CellDelta at some tick carries another hash: valid MCAP, wrong weather (and, further on, an atlas
    frame in the cell stream and a keyframe back in time).  The replay refuses those frames (its replica checks every
    hash) and serves the next seek point; no viewer ever applies a wrong atlas."""
    from flatcloud.recording.format import STREAM, Reader, Writer

    bad = tmp_path / "tampered.mcap"
    with Reader(cell_recording) as r, open(bad, "wb") as f:
        points, _ = r.scan()
        first, second = points[0].tick, points[1].tick           # the join's keyframe, the first seek point after it
        w = Writer(f, r.info.source, r.info.codec, r.info.keyframe_every)
        scene = None
        for e in r.entries():
            msg, data = e.message, e.data
            if e.channel == STREAM:
                if isinstance(msg, messages.CellDelta) and msg.tick == first + 5:
                    data = messages.encode(messages.CellDelta(msg.base_tick, msg.tick, msg.steps, bytes(16), msg.sent_at_us))
                if isinstance(msg, messages.CellKeyframe) and msg.tick == first:
                    join_key = data
                if isinstance(msg, messages.CellDelta) and msg.tick == first + 30:    # a keyframe back in time, too
                    w.stream(join_key, messages.decode(join_key), e.log_time)
                if isinstance(msg, messages.CellDelta) and msg.tick == first + 6:     # a frame of the other codec, too
                    junk = messages.encode(messages.Keyframe(msg.tick, b"\x28\xb5\x2f\xfd junk", bytes(16)))
                    w.stream(junk, messages.decode(junk), e.log_time)
                w.stream(data, messages.decode(data), e.log_time)
            elif isinstance(msg, messages.SceneUpdate):
                scene = data
            else:
                w.seek_point(scene, data, msg.tick)
        w.finish()

    async def main():
        async with replay(bad, speed=8.0) as svc:
            last = svc.feeder.segments[0][1]
            got, viewer = await asyncio.wait_for(follow(svc.url, CELLS, 1000, until=last), 30)
            return got, svc.feeder.stats
    got, stats = asyncio.run(main())
    assert stats.refused >= 3
    for tick, kind, ok, atlas in got:
        assert ok and np.array_equal(atlas, truth[tick])
    ticks = [t for t, *_ in got]
    assert first + 5 not in ticks and ticks[ticks.index(first + 4) + 1] == second   # from the tampered tick to the next point: none


def test_refusals_name_the_problem(cell_recording, tmp_path):
    with pytest.raises(RecordingError, match="not in the recording"):
        replay(cell_recording, from_tick=10**6)
    with pytest.raises(RecordingError, match="cannot read"):
        replay(tmp_path / "missing.mcap")
    out = subprocess.run([sys.executable, "-m", "flatcloud", "replay", str(tmp_path / "missing.mcap")], capture_output=True, text=True)
    assert out.returncode == 2 and "Traceback" not in out.stderr and "cannot read recording" in out.stderr


NO_OPENCL = NO_PYOPENCL + r"""
import asyncio, contextlib, sys

from flatcloud.client.session import StreamViewer
from flatcloud.server.replay.service import ReplayService
from flatcloud.proto import messages

async def main():
    async with ReplayService(sys.argv[1], port=0, speed=4.0) as svc:
        for codecs in ((messages.Codec.CELLS,), (messages.Codec.ATLAS,)):
            v = StreamViewer(svc.url, "x", reconnect=False, codecs=codecs)
            n = 0
            async with contextlib.aclosing(v.updates()) as s:
                async for u in s:
                    assert u.hash_ok
                    n += 1
                    if n == 10:
                        break
asyncio.run(main())
print("pyopencl" in sys.modules, "ok")
"""


def test_a_replay_needs_no_opencl(cell_recording, tmp_path):
    empty = tmp_path / "no-icds"
    empty.mkdir()
    env = {**os.environ, "OCL_ICD_VENDORS": str(empty)}
    out = subprocess.run([sys.executable, "-c", NO_OPENCL, str(cell_recording)], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "ok"]


def test_sim_record_replays_the_offline_run(tmp_path):
    """``flatcloud sim --record``: no daemon, the frames a live viewer would get, the weather's own times."""
    from flatcloud.server.sim.scene import default_scene
    from helpers import offline_atlases

    path = tmp_path / "sim.mcap"
    out = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--ticks", "120", "--record", str(path)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-1000:]
    truth = offline_atlases(default_scene(), 120)

    async def main():
        async with replay(path, speed=10.0, from_tick=100) as svc:
            cells, _ = await follow(svc.url, CELLS, 200, until=120)
            atlas, _ = await follow(svc.url, V1, 200, until=120)
            return cells, atlas
    for got in asyncio.run(main()):
        assert got[0][1] == "keyframe" and got[-1][0] == 120
        for tick, kind, ok, atlas in got:
            assert ok and np.array_equal(atlas, truth[tick])


def test_watch_and_render_read_a_recording_directly(cell_recording, truth, tmp_path):
    with Reader(cell_recording) as r:
        (first, last), = [tuple(s) for s in r.scan()[1]]
    state = tmp_path / "replica.npz"
    out = subprocess.run([sys.executable, "-m", "flatcloud", "watch", str(cell_recording), "--until", str(first + 30), "--quiet",
                          "--out", str(state)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "0 hash mismatches" in out.stdout, out.stderr[-800:]
    assert np.array_equal(np.load(state)["atlas"], truth[first + 30])
    png = tmp_path / "frame.png"
    out = subprocess.run([sys.executable, "-m", "flatcloud", "render", str(cell_recording), "--at", str(first + 25), "--ticks", "5",
                          "--frames", "2", "--out", str(png), "--size", "64x48"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-800:]
    assert f"tick {first + 30}:" in out.stdout and f"tick {first + 31}:" in out.stdout
    out = subprocess.run([sys.executable, "-m", "flatcloud", "render", str(cell_recording), "--at", str(first + 25), "--frames", "3",
                          "--every", "3", "--video", str(tmp_path / "lapse.webp"), "--size", "64x48"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-800:]
    assert [int(line.split()[1].rstrip(":")) for line in out.stdout.splitlines() if line.startswith("tick")] == \
        [first + 25, first + 28, first + 31]
    out = subprocess.run([sys.executable, "-m", "flatcloud", "render", str(cell_recording), "--at", str(last + 1), "--out", str(png)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "not in the recording" in out.stderr


def test_an_admin_pauses_resumes_and_seeks_a_replay(cell_recording, truth, tmp_path):
    from flatcloud.client.control import ChangeRefused, WeatherControl
    from flatcloud.server.serve.access import Tokens

    Action = messages.ReplayAction

    async def main():
        async with replay(cell_recording, speed=4.0, loop=True, tokens=Tokens.of(viewer=["v"], admin=["adm"])) as svc:
            async with WeatherControl(svc.url, "adm") as admin:
                paused = await admin.replay(Action.PAUSE)
                await asyncio.sleep(0.1)                               # a tick being read when it came still goes out
                held = svc.newest
                await asyncio.sleep(0.3)
                assert svc.newest == held and paused.ok            # nothing moves while paused
                await admin.replay(Action.RESUME)
                await wait_for(lambda: svc.newest > held)
                start = svc.feeder.ticks()[0][0]
                epoch = svc.epoch
                seek = await admin.replay(Action.SEEK, start + 30)
                await wait_for(lambda: svc.epoch != epoch)
                got, viewer = await follow(svc.url, ATLAS, 5, token="adm")
            async with WeatherControl(svc.url, "adm") as admin:          # the seek's new epoch closed every connection
                with pytest.raises(ChangeRefused, match="not in the recording"):
                    await admin.replay(Action.SEEK, 10**9)
            async with WeatherControl(svc.url, "v") as stranger:            # may watch, may not control
                with pytest.raises(ChangeRefused, match="wrong admin token"):
                    await stranger.replay(Action.PAUSE)
            return seek, got, start
    seek, got, start = asyncio.run(main())
    assert seek.ok and seek.tick == start + 30
    assert got[0][1] == "keyframe" and start + 20 <= got[0][0] <= start + 35     # from the seek point before the tick
    for tick, kind, ok, atlas in got:
        assert ok and np.array_equal(atlas, truth[tick])


def test_a_live_server_refuses_replay_control():
    from flatcloud.client.control import ChangeRefused, WeatherControl
    from flatcloud.server.serve.access import Tokens
    from flatcloud.server.serve.service import WeatherService
    from helpers import small_scene

    async def main():
        async with WeatherService(small_scene(), port=0, tokens=Tokens.of(admin=["adm"])) as svc:
            async with WeatherControl(svc.url, "adm") as admin:
                with pytest.raises(ChangeRefused, match="does not replay a recording"):
                    await admin.replay(messages.ReplayAction.PAUSE)
    asyncio.run(main())


def test_control_seeks_a_replay_from_the_shell(cell_recording, tmp_path):
    tokens = tmp_path / "tokens.toml"
    tokens.write_text('viewer = ["view-token-0123456789"]\nadmin = ["admin-token-0123456789"]\n')
    tokens.chmod(0o600)
    admin = tmp_path / "admin"
    admin.write_text("admin-token-0123456789\n")
    port_file = tmp_path / "port"
    proc = subprocess.Popen([sys.executable, "-m", "flatcloud", "replay", str(cell_recording), "--port", "0", "--port-file", str(port_file),
                             "--token-file", str(tokens), "--loop"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        from flatcloud.core.ports import wait_for_port_file

        url = f"ws://127.0.0.1:{wait_for_port_file(port_file, proc, 60)[0]}"
        control = [sys.executable, "-m", "flatcloud", "control", url]
        with Reader(cell_recording) as r:
            first = r.scan()[1][0][0]
        out = subprocess.run([*control, f"seek:{first + 40}", "--token-file", str(admin)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and f"replay seek: at tick {first + 40}" in out.stdout, out.stderr[-500:]
        out = subprocess.run([*control, "seek:soon", "--token-file", str(admin)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and "seek:TICK needs a tick" in out.stderr
        out = subprocess.run([*control, '{"wind": [1]}', "--token-file", str(admin)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 3 and "read-only" in out.stderr
    finally:
        proc.terminate()
        proc.wait()
