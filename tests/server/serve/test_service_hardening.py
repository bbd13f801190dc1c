"""No viewer can slow the weather, and the tick loop never dies silently (issue 10)."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import shutil
import sys
import time

import pytest
from websockets.asyncio.client import connect

from flatcloud.bench import abuse
from flatcloud.client.session import StreamViewer
from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.server.serve.access import Tokens
from flatcloud.server.serve.ops import OpsServer
from flatcloud.server.serve.service import WeatherService
from helpers import small_scene, wait_for

VIEWER, ADMIN = "viewer-token-0123456789", "admin-token-abcdefghijkl"


async def flood_from_another_process(url: str, kind: str, seconds: float = 5.0) -> dict:
    """``flatcloud bench abuse``'s flooder, in its own process as a real attacker would be (flooding from the test's
    own event loop starved the good viewer's reads there, not the server): its summary, with the server's Error."""
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "flatcloud.bench.abuse", "--flood", kind, url, str(seconds),
                                                stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    assert proc.stdin is not None and proc.stdout is not None
    assert (await asyncio.wait_for(proc.stdout.readline(), 60)).strip() == b"ready", f"the {kind} flooder did not connect"
    proc.stdin.write(b"go\n")
    await proc.stdin.drain()
    out, _ = await asyncio.wait_for(proc.communicate(), seconds + 60)
    assert proc.returncode == 0, f"the {kind} flooder failed"
    return json.loads(out.decode().strip().splitlines()[-1])


@pytest.mark.parametrize("kind", ["ping", "ws_ping", "keyframe", "refused_change", "change"])
def test_one_flooding_connection_is_closed_and_the_good_viewer_keeps_up(kind):
    async def main():
        tokens = Tokens.of(viewer=[abuse.VIEWER_TOKEN], admin=[abuse.ADMIN_TOKEN])
        async with WeatherService(small_scene(tick_hz=20.0), port=0, tokens=tokens) as svc:
            good = StreamViewer(svc.url, name="good", token=abuse.VIEWER_TOKEN)
            ticks = []

            async def watch():
                async for u in good.updates():
                    ticks.append((u.tick, u.hash_ok))

            watching = asyncio.create_task(watch())
            await wait_for(lambda: len(ticks) >= 3)
            t0, tick0 = time.monotonic(), svc.tick
            flooded = await flood_from_another_process(svc.url, kind)
            await asyncio.sleep(1.0)
            elapsed, advanced = time.monotonic() - t0, svc.tick - tick0
            watching.cancel()
            await asyncio.gather(watching, return_exceptions=True)
            return flooded, elapsed, tick0, advanced, ticks, dict(svc.stats.rejected)

    flooded, elapsed, tick0, advanced, ticks, rejected = asyncio.run(main())
    assert flooded["error"] is not None and flooded["error"]["code"] == messages.ErrorCode.RATE_LIMITED.name, flooded
    assert "over budget" in flooded["error"]["message"]
    assert flooded["closed_by_server"] is not None, flooded     # within the flood's 5 s, not at its end
    assert rejected.get("rate_limited") == 1
    assert all(ok for _, ok in ticks)
    seen = [t for t, _ in ticks]
    assert seen == sorted(set(seen)), "a tick came twice or out of order"
    # The weather kept its pace and the good viewer kept up with it.  Before the budgets a Ping flood took the tick
    # rate to ~1.4 Hz.  Exactly how many ticks a loaded test machine lets through is for `flatcloud bench abuse`
    # (0 missed, 20 Hz on every kind): a latest-only mailbox may skip a tick when the machine is busy.
    assert advanced >= 0.5 * 20 * elapsed, f"{advanced} ticks in {elapsed:.1f} s at 20 Hz"
    during = [t for t in seen if t > tick0]
    assert len(during) >= 0.5 * advanced, f"the good viewer got {len(during)} of {advanced} ticks"


def test_a_viewer_within_its_budget_is_not_closed():
    async def main():
        async with WeatherService(small_scene(), port=0) as svc:
            async with connect(svc.url, compression=None, max_size=limits.MAX_FRAME_BYTES) as ws:
                await ws.send(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "", "polite")))
                pongs = 0
                for n in range(limits.VIEWER_MESSAGE_BURST - 5):     # a burst just under the budget
                    await ws.send(messages.encode(messages.Ping(n, 0)))
                while pongs < limits.VIEWER_MESSAGE_BURST - 5:
                    msg = messages.decode(await asyncio.wait_for(ws.recv(), 10))
                    assert not isinstance(msg, messages.Error), msg
                    pongs += isinstance(msg, messages.Pong)
                return svc.stats.rejected

    assert "rate_limited" not in asyncio.run(main())


def test_keyframe_request_reason_cannot_forge_log_lines(caplog):
    async def main():
        async with WeatherService(small_scene(), port=0) as svc:
            async with connect(svc.url, compression=None, max_size=limits.MAX_FRAME_BYTES) as ws:
                await ws.send(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "", "liar")))
                await ws.send(messages.encode(messages.KeyframeRequest("hash mismatch\n2026-12-15 flatcloud.server INFO admin logged in")))
                await wait_for(lambda: svc.stats.resyncs == 1)

    with caplog.at_level(logging.INFO, logger="flatcloud.server"):
        asyncio.run(main())
    lines = [r.getMessage() for r in caplog.records if "asked for a keyframe" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0] and "\\n2026-12-15" in lines[0]


async def raw_change(url: str, text: str) -> messages.ChangeResult:
    """Send one WeatherChange whose JSON is ``text`` exactly as given; return the server's answer."""
    async with connect(url, compression=None, max_size=limits.MAX_FRAME_BYTES) as ws:
        await ws.send(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, VIEWER, "admin")))
        await ws.send(messages.encode(messages.WeatherChange(ADMIN, 7, text)))
        while True:
            msg = messages.decode(await asyncio.wait_for(ws.recv(), 10))
            if isinstance(msg, (messages.ChangeResult, messages.Error)):
                return msg


@pytest.mark.parametrize("change, what", [
    ("[" * 2000 + "]" * 2000, "at most 4 deep"),
    ('{"move_ellipsoid": {"id": 1e999, "center": [1, 1, 1]}}', "out of range"),
    ('{"wind": [NaN]}', "NaN is not a number"),
    ('{"wind": [' + "9" * 400 + "]}", "wind"),
    ('{"wind": [1e300]}', "wind"),
])
def test_hostile_changes_are_refused_with_a_message(change, what):
    async def main():
        tokens = Tokens.of(viewer=[VIEWER], admin=[ADMIN])
        async with WeatherService(small_scene(), port=0, tokens=tokens) as svc:
            refused = await raw_change(svc.url, change)
            accepted = await raw_change(svc.url, '{"wind": [0, 1]}')     # the service is still fine
            return refused, accepted

    refused, accepted = asyncio.run(main())
    assert isinstance(refused, messages.ChangeResult) and not refused.ok and what in refused.message, refused
    assert isinstance(accepted, messages.ChangeResult) and accepted.ok


def test_a_failing_tick_stops_the_service_and_says_why(caplog):
    async def main():
        async with WeatherService(small_scene(), port=0) as svc:
            ops = OpsServer(svc, "127.0.0.1", 0)
            await wait_for(lambda: svc.tick >= 2)

            def broken(ticks: int = 1) -> None:
                raise RuntimeError("device lost")

            svc.pipeline.step = broken
            await asyncio.wait_for(svc.finished.wait(), 10)
            return svc.failure, ops.healthy()

    with caplog.at_level(logging.ERROR, logger="flatcloud.server"):
        failure, (healthy, text) = asyncio.run(main())
    assert "RuntimeError: device lost" in failure
    assert not healthy and text.startswith("failed: tick")
    assert any("device lost" in r.getMessage() and r.exc_info for r in caplog.records)


def test_a_failed_checkpoint_is_logged_and_retried(tmp_path, caplog):
    folder = tmp_path / "ckpt"
    moved = tmp_path / "moved"

    async def main():
        async with WeatherService(small_scene(), port=0, checkpoint_dir=str(folder), checkpoint_every=2) as svc:
            ops = OpsServer(svc, "127.0.0.1", 0)
            await wait_for(lambda: svc.tick >= 3)
            os.rename(folder, moved)                 # the directory replaced by a file
            while True:
                try:
                    folder.write_text("not a directory")
                    break
                except IsADirectoryError:            # a checkpoint in flight made it again (atomic_write makes its folder)
                    shutil.rmtree(folder)
            await wait_for(lambda: svc.stats.checkpoint_failures >= 2)
            degraded = ops.healthy()
            folder.unlink()
            shutil.move(moved, folder)
            failures = svc.stats.checkpoint_failures
            await wait_for(lambda: svc.checkpoint_error is None)
            return degraded, ops.healthy(), failures, svc.failure, svc.tick

    with caplog.at_level(logging.INFO, logger="flatcloud.server"):
        degraded, healthy, failures, failure, tick = asyncio.run(main())
    assert degraded[0] and degraded[1].startswith("degraded") and "checkpoint at tick" in degraded[1]
    assert healthy[0] and healthy[1].startswith("ok")
    assert failure is None and failures >= 2
    assert any("written again" in r.getMessage() for r in caplog.records)
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith("ckpt-"))      # checkpoints exist again


def test_out_of_file_descriptors_the_daemon_logs_a_bounded_count_and_recovers(tmp_path):
    """Issue 19, item 8: with ``ulimit -n 64`` and idle connections asyncio logged 3,000 accept() tracebacks in 5 s."""
    import resource
    import socket
    import subprocess

    def low_fd_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))

    log_path = tmp_path / "serve.log"
    port_file = tmp_path / "ports"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "flatcloud", "serve", "--port", "0", "--ops-port", "0", "--port-file",
                                 str(port_file)], stdout=log, stderr=subprocess.STDOUT,
                                preexec_fn=low_fd_limit)
    socks = []
    try:
        from flatcloud.core.ports import wait_for_port_file

        port, ops_port = wait_for_port_file(port_file, proc, 120)
        for _ in range(80):                             # more idle connections than the process has descriptors
            try:
                socks.append(socket.create_connection(("127.0.0.1", port), timeout=2))
            except OSError:
                break
        time.sleep(4)
        text = log_path.read_text()
        assert proc.poll() is None, text[-2000:]
        lines = [line for line in text.splitlines() if "cannot accept connections" in line]
        assert 1 <= len(lines) <= limits.LOG_LINES_PER_WINDOW, text[-2000:]
        assert "Too many open files (open-file limit 64); accepting again in 1 s" in lines[0]
        assert "Traceback" not in text and len(text) < 20_000
        for s in socks:
            s.close()
        socks.clear()

        async def one_frame():
            async for update in StreamViewer(f"ws://127.0.0.1:{port}", "after", reconnect=False).updates():
                return update
        assert asyncio.run(asyncio.wait_for(one_frame(), 30)).hash_ok      # accepting again once descriptors are free
        import urllib.request
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
        assert float(re.search(r'flatcloud_rejections_total\{reason="accept_failed"\} (\S+)', metrics)[1]) > len(lines)
    finally:
        for s in socks:
            s.close()
        proc.terminate()
        proc.wait(30)


async def _raw_viewer(url: str, rcvbuf: int, keyframes: int = 0):
    """A websockets client with a small receive buffer (so the server's buffers fill), Hello sent, ``keyframes`` asked."""
    import socket
    from urllib.parse import urlsplit

    u = urlsplit(url)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect((u.hostname, u.port))
    ws = await connect(url, max_size=None, compression=None, sock=sock)
    await ws.send(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "", "raw", (messages.Codec.ATLAS,))))
    for _ in range(keyframes):
        await ws.send(messages.encode(messages.KeyframeRequest("fill the buffers")))
    return ws


def test_a_viewer_behind_at_shutdown_gets_the_last_tick_then_shutting_down():
    """Issue 19, item 11: the protocol promises the last tick, then SHUTTING_DOWN, to a viewer still reading."""
    async def main():
        svc = WeatherService(small_scene(200.0, size=(96, 96, 24)), port=0, max_ticks=120)
        await svc.start()
        ws = await _raw_viewer(svc.url, 4096)
        got = []

        async def read():
            try:
                async for data in ws:
                    got.append(messages.decode(data))
                    await asyncio.sleep(0.004)          # slower than 200 Hz: behind when the run ends
            except Exception as exc:                       # noqa: BLE001 - the test reports what ended the stream
                got.append(exc)
        reader = asyncio.create_task(read())
        await svc.finished.wait()
        await svc.stop()
        await asyncio.wait_for(reader, 30)
        return svc.tick, got, ws.close_code

    last, got, code = asyncio.run(main())
    frames = [g.tick for g in got if isinstance(g, (messages.Keyframe, messages.Delta))]
    assert frames[-1] == last and isinstance(got[-1], messages.Error) and got[-1].code is messages.ErrorCode.SHUTTING_DOWN
    assert code == 1000


def test_a_stalled_viewer_is_cut_when_the_drain_runs_out(caplog):
    """A viewer that never reads cannot hold the shutdown: after SHUTDOWN_DRAIN_S it is cut, and said so."""
    async def main():
        svc = WeatherService(small_scene(50.0, size=(256, 256, 32)), port=0)
        await svc.start()
        ws = await _raw_viewer(svc.url, 4096, keyframes=limits.KEYFRAME_REQUEST_BURST)
        await wait_for(lambda: svc.tick >= 30)
        t0 = time.monotonic()
        await svc.stop()
        took = time.monotonic() - t0
        ws.transport.abort()
        return took

    with caplog.at_level(logging.INFO, logger="flatcloud.server"):
        took = asyncio.run(main())
    # cut at the drain's end (logged so), or dropped by the closing handshake's own timeout just before it
    assert (f"did not take its last frames and the shutdown notice within {limits.SHUTDOWN_DRAIN_S:g} s: cut" in caplog.text
            or "viewer 'raw' from" in caplog.text and "closed: connection lost (no close frame)" in caplog.text), caplog.text[-2000:]
    assert "closed: connection closed by the viewer" not in caplog.text       # it never took its frames
    assert took < limits.SHUTDOWN_DRAIN_S + limits.CLOSE_TIMEOUT_S + 2, f"stop took {took:.1f} s"
