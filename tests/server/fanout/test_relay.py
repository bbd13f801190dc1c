"""Relays over loopback: an origin publishing to a nats-server started here, relays in their own processes, viewers.

Every viewer checks each frame's hash (the relay forwards the origin's bytes)
and compares its replica to the offline simulation at that tick.  A viewer
that was sent a delta not starting at its baseline would fail to apply it and
ask for a keyframe: ``resyncs == 0`` says no viewer was ever sent a wrong frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers import offline_atlases, small_scene, wait_for

pytest.importorskip("nats")

from flatcloud.client.session import StreamViewer  # noqa: E402
from flatcloud.core.ports import wait_for_port_file  # noqa: E402
from fanout_helpers import ATLAS, CELLS, KEYFRAME_EVERY, WEATHER, start_origin, stop_origin  # noqa: E402

TICK_HZ = 10.0
START_TIMEOUT_S = 60.0


def start_relay(folder, nats_url, *args):
    port_file = folder / f"relay-{time.monotonic_ns()}"
    log = open(folder / f"{port_file.name}.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "flatcloud", "relay", "--nats", nats_url, "--weather", WEATHER, "--port", "0",
                             "--port-file", str(port_file), *args], stdout=log, stderr=subprocess.STDOUT)
    ports = wait_for_port_file(port_file, proc, START_TIMEOUT_S)
    return proc, ports


@contextlib.contextmanager
def relays(folder, nats_url, n, *args):
    procs = []
    try:
        for _ in range(n):
            procs.append(start_relay(folder, nats_url, *args))
        yield procs
    finally:
        for proc, _ in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc, _ in procs:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()


class Watcher:
    """A viewer that checks every frame against the offline run and remembers where each came from."""

    def __init__(self, urls, offline, name, codecs=None):
        self.viewer = StreamViewer(urls, name) if codecs is None else StreamViewer(urls, name, codecs=codecs)
        self.offline = offline
        self.updates: list[tuple[int, str, int, float]] = []      # (tick, url, epoch, received at)
        self.wrong: list[str] = []
        self.task: asyncio.Task | None = None

    def start(self, until=None):
        self.task = asyncio.create_task(self._run(until))
        return self

    async def _run(self, until):
        async for u in self.viewer.updates():
            v = self.viewer
            if not u.hash_ok:
                self.wrong.append(f"tick {u.tick}: hash mismatch")
            elif u.tick not in self.offline:
                self.wrong.append(f"tick {u.tick}: beyond the offline run")
            elif not np.array_equal(v.replica.atlas, self.offline[u.tick]):
                self.wrong.append(f"tick {u.tick}: replica differs from the offline sim")
            self.updates.append((u.tick, v.url, v.welcome.epoch, time.monotonic()))
            if until is not None and u.tick >= until:
                return

    @property
    def tick(self):
        """The newest tick it applied; raises when its viewer gave up (so a wait on it says why, not just "timed out")."""
        if self.task is not None and self.task.done() and not self.task.cancelled() and self.task.exception() is not None:
            raise AssertionError(f"viewer {self.viewer.name} stopped at tick {self.updates[-1][0] if self.updates else -1}: "
                                 f"{self.task.exception()!r}")
        return self.updates[-1][0] if self.updates else -1

    async def stop(self):
        if self.task is not None:
            self.task.cancel()
            await asyncio.gather(self.task, return_exceptions=True)


def _metric(ops_port, name):
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics").read().decode()
    return float(next(line.split()[1] for line in text.splitlines() if line.startswith(name + " ")))


def wait_healthy(ops_port, timeout=START_TIMEOUT_S):
    """Until the relay's /healthz answers 200 (it has the origin's stream)."""
    import urllib.error
    import urllib.request

    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/healthz") as r:
                if r.status == 200:
                    return
        except urllib.error.URLError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"the relay's /healthz never answered 200 in {timeout} s")
        time.sleep(0.05)


def urls(ports_list, first):
    """Every relay's URL, starting at relay ``first`` (so viewers spread over the relays)."""
    all_urls = [f"ws://127.0.0.1:{ports[0]}" for _, ports in ports_list]
    return all_urls[first:] + all_urls[:first]


@pytest.mark.slow
def test_origin_three_relays_sixty_viewers_all_equal_the_offline_sim(tmp_path, nats_server):
    scene = small_scene(tick_hz=TICK_HZ, size=(16, 12, 6))
    offline = offline_atlases(scene, 400)
    until = 30

    async def main(procs):
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            early = [Watcher(urls(procs, i % 3), offline, f"early{i}").start(until) for i in range(40)]
            await wait_for(lambda: all(w.updates for w in early), 60)
            await wait_for(lambda: svc.tick > KEYFRAME_EVERY, 60)     # a keyframe past tick 0 is retained for the late ones
            late = [Watcher(urls(procs, i % 3), offline, f"late{i}").start(until) for i in range(20)]
            everyone = early + late
            await asyncio.wait_for(asyncio.gather(*(w.task for w in everyone)), 120)
            return everyone, pub.stats
        finally:
            await stop_origin(svc, pub)

    with relays(tmp_path, nats_server.url, 3) as procs:
        everyone, published = asyncio.run(main(procs))
    assert all(not w.wrong for w in everyone), [w.wrong for w in everyone if w.wrong][:3]
    assert all(w.tick >= until and w.viewer.resyncs == 0 for w in everyone)
    served_by = {w.updates[0][1] for w in everyone}
    assert len(served_by) == 3                                   # every relay served viewers
    late_first = [w.updates[0][0] for w in everyone[40:]]
    assert min(late_first) > 0                                   # the late ones joined mid-stream, from a retained keyframe
    # the origin published each tick once, whatever the number of viewers: about one delta per tick plus a keyframe every few
    assert published.published <= (published.keyframes + 1) * 2 + max(w.tick for w in everyone) * 2 + 10


@pytest.mark.slow
def test_kill_9_a_relay_its_viewers_fail_over_and_resync(tmp_path, nats_server):
    scene = small_scene(tick_hz=TICK_HZ, size=(16, 12, 6))
    offline = offline_atlases(scene, 400)

    async def main(procs):
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            victims = [Watcher(urls(procs, 0), offline, f"v{i}").start() for i in range(10)]
            await wait_for(lambda: all(w.tick >= 5 for w in victims), 60)
            os.kill(procs[0][0].pid, signal.SIGKILL)
            killed_at = time.monotonic()
            at_kill = [w.tick for w in victims]
            other = urls(procs, 1)[0]
            await wait_for(lambda: all(w.updates[-1][1] == other and w.tick >= t + 10 for w, t in zip(victims, at_kill)), 60)
            gaps = [min(u[3] for u in w.updates if u[1] == other) - killed_at for w in victims]
            for w in victims:
                await w.stop()
            return victims, gaps
        finally:
            await stop_origin(svc, pub)

    with relays(tmp_path, nats_server.url, 2) as procs:
        victims, gaps = asyncio.run(main(procs))
    print(f"failover after kill -9: first frame from the other relay after {max(gaps):.2f} s at most")
    assert all(not w.wrong and w.viewer.resyncs == 0 for w in victims), [w.wrong for w in victims if w.wrong][:3]
    assert all(w.viewer.reconnects >= 1 for w in victims)


@pytest.mark.slow
def test_restarting_nats_server_relays_resume_and_no_viewer_gets_a_wrong_frame(tmp_path, nats_server):
    scene = small_scene(tick_hz=TICK_HZ, size=(16, 12, 6))
    offline = offline_atlases(scene, 600)

    async def main(procs):
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            watchers = [Watcher(urls(procs, i % 2), offline, f"w{i}", CELLS if i % 4 < 2 else ATLAS).start()
                        for i in range(10)]
            await wait_for(lambda: all(w.tick >= 5 for w in watchers), 60)
            before = [w.viewer.reconnects for w in watchers]      # a viewer may have been refused before its relay had the stream
            await asyncio.to_thread(nats_server.kill)             # SIGKILL; away longer than a publish waits for its ack,
            await asyncio.sleep(3.0)                              # so the origin drops frames and the relays see gaps
            await asyncio.to_thread(nats_server.start)            # the same port and store
            restarted_at, t0 = svc.tick, time.monotonic()
            await wait_for(lambda: all(w.tick >= restarted_at + 20 for w in watchers), 90)
            for w in watchers:
                await w.stop()
            for (codec,) in (CELLS, ATLAS):         # resync: from the restart to the first frame at the tick the origin was at
                mine = [w for w in watchers if w.viewer.codecs == (codec,)]
                back = [min(u[3] for u in w.updates if u[0] >= restarted_at) - t0 for w in mine]
                print(f"nats-server restart: {codec.name.lower()} viewers back at the origin's tick after "
                      f"{min(back):.2f}..{max(back):.2f} s")
            return watchers, pub.stats, before
        finally:
            await stop_origin(svc, pub)

    with relays(tmp_path, nats_server.url, 2, "--ops-port", "0") as procs:
        watchers, published, before = asyncio.run(main(procs))
        recoveries = [_metric(ports[1], "flatcloud_relay_recoveries_total") for _, ports in procs]
    assert published.failures > 0                                   # the outage outlasted a publish's wait for its ack
    assert all(r >= 2 for r in recoveries)                          # each relay read the last values again on reconnecting
    assert all(not w.wrong and w.viewer.resyncs == 0 for w in watchers), [w.wrong for w in watchers if w.wrong][:3]
    assert [w.viewer.reconnects for w in watchers] == before        # the relays kept their viewers through the outage
    assert all(len({u[2] for u in w.updates}) == 1 for w in watchers)
    assert sorted(w.viewer.welcome.codec.name for w in watchers) == ["ATLAS"] * 4 + ["CELLS"] * 6    # both codecs went through


@pytest.mark.slow
def test_restarting_the_origin_a_new_epoch_everyone_resyncs(tmp_path, nats_server):
    scene = small_scene(tick_hz=TICK_HZ, size=(16, 12, 6))
    offline = offline_atlases(scene, 400)

    async def main(procs):
        svc, pub = await start_origin(scene, nats_server.url)
        watchers = [Watcher(urls(procs, i % 2), offline, f"w{i}").start() for i in range(10)]
        try:
            await wait_for(lambda: all(w.tick >= 10 for w in watchers), 60)
            first_epoch = svc.epoch
        finally:
            await stop_origin(svc, pub)
        svc, pub = await start_origin(scene, nats_server.url)           # a new epoch, from tick 0 again
        try:
            await wait_for(lambda: all(w.updates[-1][2] == svc.epoch and w.tick >= 10 for w in watchers), 90)
            for w in watchers:
                await w.stop()
            return watchers, first_epoch, svc.epoch
        finally:
            await stop_origin(svc, pub)

    with relays(tmp_path, nats_server.url, 2) as procs:
        watchers, old, new = asyncio.run(main(procs))
    assert new > old
    for w in watchers:
        assert not w.wrong, w.wrong[:3]
        epochs = [u[2] for u in w.updates]
        assert epochs[0] == old and epochs[-1] == new and epochs == sorted(epochs)
        assert w.viewer.reconnects >= 1                                # the relay closed it at the new epoch: a new Welcome


@pytest.mark.slow
def test_relay_checks_tokens_refuses_weather_changes_and_serves_ops(tmp_path, nats_server):
    import urllib.request

    from flatcloud.proto import messages
    from flatcloud.proto.session import ViewerSession
    from websockets.asyncio.client import connect

    tokens = tmp_path / "tokens.toml"
    tokens.write_text('viewer = ["viewer-token-0123456789abcdef"]\nadmin = ["admin-token-0123456789abcdef"]\n')
    os.chmod(tokens, 0o600)
    scene = small_scene(tick_hz=TICK_HZ, size=(16, 12, 6))

    async def talk(url, token, change=False):
        session = ViewerSession(token, "t")
        events = []
        async with connect(url, compression=None, max_size=None) as ws:
            for d in session.data_to_send():
                await ws.send(d)
            async for data in ws:
                got = session.receive(data)
                events += got
                if change and any(isinstance(e, messages.Keyframe) for e in got):
                    session.change_weather("admin-token-0123456789abcdef", 7, '{"wind": [1, 1, 1, 1, 1, 1]}')
                for d in session.data_to_send():
                    await ws.send(d)
                if session.closed or any(isinstance(e, messages.ChangeResult) for e in events) or (not change and any(
                        isinstance(e, messages.Keyframe) for e in events)):
                    break
        return events

    async def main(url, ops):
        svc, pub = await start_origin(scene, nats_server.url)
        try:
            await asyncio.sleep(1.0)
            refused = await talk(url, "wrong")
            ok = await talk(url, "viewer-token-0123456789abcdef")
            change = await talk(url, "admin-token-0123456789abcdef", change=True)
            health = await asyncio.to_thread(lambda: urllib.request.urlopen(f"http://127.0.0.1:{ops}/healthz").read().decode())
            metrics = await asyncio.to_thread(lambda: urllib.request.urlopen(f"http://127.0.0.1:{ops}/metrics").read().decode())
            return refused, ok, change, health, metrics
        finally:
            await stop_origin(svc, pub)

    with relays(tmp_path, nats_server.url, 1, "--token-file", str(tokens), "--ops-port", "0") as procs:
        (proc, ports), = procs
        refused, ok, change, health, metrics = asyncio.run(main(f"ws://127.0.0.1:{ports[0]}", ports[1]))
    assert any(getattr(e, "code", None) is messages.ErrorCode.UNAUTHORIZED for e in refused)
    assert not any(isinstance(e, (messages.Keyframe, messages.Welcome)) for e in refused)
    assert any(isinstance(e, messages.Keyframe) for e in ok)
    result = next(e for e in change if isinstance(e, messages.ChangeResult))
    assert not result.ok and "relay" in result.message and "origin" in result.message
    assert health.startswith("ok tick")
    assert "flatcloud_relay_frames_received_total" in metrics and 'reason="unauthorized"' in metrics


def test_relay_command_refuses_bad_flags(capsys):
    from flatcloud.commands import main

    assert main(["relay", "--nats", "http://127.0.0.1:4222"]) == 2
    assert "nats://" in capsys.readouterr().err
    assert main(["relay", "--nats", "nats://127.0.0.1:4222", "--weather", "a.b"]) == 2
    assert "weather name" in capsys.readouterr().err
    assert main(["relay", "--nats", "nats://127.0.0.1:4222", "--nats-user", "u"]) == 2
    assert "go together" in capsys.readouterr().err


def test_relay_reports_an_unreachable_nats(capsys):
    from flatcloud.commands import main

    assert main(["relay", "--nats", "nats://127.0.0.1:1", "--port", "0"]) == 3
    assert "cannot reach NATS" in capsys.readouterr().err


def test_serve_and_watch_refuse_bad_relay_flags(capsys):
    from flatcloud.commands import main

    assert main(["serve", "--nats", "nats://127.0.0.1:4222", "--weather", "a b"]) == 2
    assert "weather name" in capsys.readouterr().err
    assert main(["serve", "--nats", "nats://127.0.0.1:4222", "--nats-keyframe-every", "1000", "--nats-retention", "5"]) == 2
    assert "age out" in capsys.readouterr().err
    assert main(["serve", "--nats", "nats://127.0.0.1:4222", "--nats-token-file", "/nonexistent/token"]) == 2
    assert "--nats-token-file" in capsys.readouterr().err
    assert main(["watch", "ws://127.0.0.1:1", "http://127.0.0.1:2"]) == 2
    assert "ws://HOST:PORT" in capsys.readouterr().err


@pytest.mark.slow
def test_serve_nats_relay_and_watch_from_the_command_line(tmp_path, nats_server, capsys):
    from helpers import start_daemon

    from flatcloud.commands import main

    origin, (port,) = start_daemon(tmp_path, "--port", "0", "--nats", nats_server.url, "--weather", WEATHER, "--ticks", "2000")
    try:
        with relays(tmp_path, nats_server.url, 1, "--ops-port", "0") as procs:
            (_, ports), = procs
            relay_url, origin_url = f"ws://127.0.0.1:{ports[0]}", f"ws://127.0.0.1:{port}"
            # A relay without the origin's stream yet refuses viewers ("try again"), which watch counts as a
            # reconnect: watch once the relay says it is streaming.
            wait_healthy(ports[1])
            assert main(["watch", relay_url, origin_url, "--ticks", "15", "--quiet"]) == 0
    finally:
        origin.send_signal(signal.SIGTERM)
        origin.wait(30)
    out = capsys.readouterr().out
    assert "0 hash mismatches, 0 resyncs, 0 reconnects" in out and "valid" in out
