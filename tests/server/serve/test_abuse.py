"""Abuse test: 10,000 malformed or hostile inputs against a live daemon while a good viewer stays in sync; floods on NATS
against a relay (``flatcloud bench abuse``'s NATS kinds)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import os
import time
import urllib.request

import numpy as np
import psutil
import pytest

from flatcloud.client.session import StreamViewer
from flatcloud.commands import main
from flatcloud.proto import messages
from helpers import start_daemon

TOKEN = "viewer-token-0123456789"
INPUTS = 10_000
SLOWLORIS = 40


def frame(payload: bytes, opcode: int = 2, claim: int | None = None) -> bytes:
    """A masked client WebSocket frame; ``claim`` lies about the payload length."""
    n = len(payload) if claim is None else claim
    head = bytes([0x80 | opcode])
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 1 << 16:
        head += bytes([0x80 | 126]) + n.to_bytes(2, "big")
    else:
        head += bytes([0x80 | 127]) + n.to_bytes(8, "big")
    mask = os.urandom(4)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def test_ten_thousand_hostile_inputs(tmp_path):
    tokens = tmp_path / "tokens.toml"
    tokens.write_text(f'viewer = ["{TOKEN}"]\n')
    server, (ws_port, ops_port) = start_daemon(tmp_path, "--port", "0", "--ops-port", "0", "--token-file", str(tokens), "--max-per-ip", "200")
    try:
        result = asyncio.run(attack(ws_port, psutil.Process(server.pid)))
        health = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/healthz", timeout=10).status
        alive = server.poll() is None
    finally:
        server.terminate()
        server.wait(timeout=30)
    outcomes, good, rss_before, rss_after, slow_closed, elapsed = result
    print(f"abuse: {outcomes}, {slow_closed} slowloris cut off, good viewer {len(good)} frames, "
          f"server RSS {rss_before >> 20} -> {rss_after >> 20} MiB in {elapsed:.1f} s")
    assert alive and health == 200
    assert sum(outcomes.values()) == INPUTS, outcomes
    assert outcomes.get("hung", 0) == 0, outcomes
    assert slow_closed == SLOWLORIS                     # every slowloris handshake was cut off by the server
    ticks = [u.tick for u in good]
    assert all(u.hash_ok for u in good) and ticks == sorted(ticks)
    assert ticks[-1] - ticks[0] >= 0.5 * 20 * elapsed, f"the good viewer advanced {ticks[-1] - ticks[0]} ticks in {elapsed:.0f} s"
    assert rss_after - rss_before < 64 << 20, f"server memory grew by {(rss_after - rss_before) >> 20} MiB"


async def attack(port: int, proc: psutil.Process):
    key = base64.b64encode(os.urandom(16)).decode()
    handshake = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()
    hello = messages.encode(messages.Hello(messages.PROTOCOL_VERSION, TOKEN, "attacker"))
    rng = np.random.default_rng(7)

    def hostile(n: int) -> tuple[bytes, bool]:
        """(bytes to send, whether they start with a valid handshake)"""
        kind = n % 11
        if kind == 0:
            return rng.bytes(int(rng.integers(1, 400))), False
        if kind == 1:
            return handshake[: int(rng.integers(1, len(handshake)))], False
        if kind == 9:
            return b"", False
        body = {
            2: frame(rng.bytes(int(rng.integers(1, 300)))),
            3: frame(b"\x00" * 10, claim=1000)[:20],
            4: frame(b"", claim=1 << 40)[:14],
            5: frame(b"not binary", opcode=1),
            6: frame(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "wrong-token-000000000", "x"))),
            7: frame(messages.encode(messages.Hello(99, TOKEN, "x"))),
            8: frame(messages.encode(messages.KeyframeRequest("before hello"))),
            10: frame(bytes(b ^ (1 << int(rng.integers(0, 8))) if i == int(rng.integers(0, len(hello))) else b for i, b in enumerate(hello))),
        }[kind]
        return handshake + body, True

    outcomes: dict[str, int] = {}
    sem = asyncio.Semaphore(48)

    async def one(n: int) -> None:
        data, _ = hostile(n)
        async with sem:
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                outcomes["refused"] = outcomes.get("refused", 0) + 1
                return
            try:
                writer.write(data)
                await writer.drain()
                if n % 11 in (0, 1, 3, 4, 9):
                    writer.write_eof()      # half-close: a truncated input, not a slowloris (those are below)
                # the first answer (an HTTP error, an Error frame, a close frame) or EOF; a hostile
                # client never completes the closing handshake, the server's close timeout ends it
                reply = await asyncio.wait_for(reader.read(1 << 20), 8.0)
                outcome = "answered" if reply else "closed"
            except TimeoutError:
                outcome = "hung"
            except (ConnectionError, OSError):
                outcome = "reset"
            finally:
                writer.close()
                with contextlib.suppress(Exception):
                    await writer.wait_closed()
            outcomes[outcome] = outcomes.get(outcome, 0) + 1

    async def slowloris() -> bool:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            for i in range(30):                       # one byte a second: never finishes within 5 s
                writer.write(handshake[i:i + 1])
                await writer.drain()
                await asyncio.sleep(1.0)
                if reader.at_eof():
                    return True
            return await asyncio.wait_for(reader.read(), 2.0) == b"" or reader.at_eof()
        except (ConnectionError, OSError):
            return True
        finally:
            writer.close()

    good = []
    viewer = StreamViewer(f"ws://127.0.0.1:{port}", "good", TOKEN, reconnect=False)

    async def follow():
        async with contextlib.aclosing(viewer.updates()) as stream:
            async for u in stream:
                good.append(u)

    follower = asyncio.create_task(follow())
    while len(good) < 5:
        await asyncio.sleep(0.05)
    rss_before = proc.memory_info().rss
    t0 = time.monotonic()
    slow = [asyncio.create_task(slowloris()) for _ in range(SLOWLORIS)]
    for start in range(0, INPUTS, 500):
        await asyncio.gather(*(one(n) for n in range(start, min(INPUTS, start + 500))))
    slow_closed = sum(await asyncio.gather(*slow))
    elapsed = time.monotonic() - t0
    rss_after = proc.memory_info().rss
    follower.cancel()
    await asyncio.gather(follower, return_exceptions=True)
    return outcomes, [u for u in good], rss_before, rss_after, slow_closed, elapsed


def test_floods_on_nats_are_dropped_by_the_relay_at_a_bounded_log_rate(tmp_path):
    """``flatcloud bench abuse``'s NATS kinds, briefly: junk, unsigned frames and an Error on the keyframe subject, each
    published as fast as nats-py can at a relay with a good viewer; every one is dropped for its reason, logged
    within the relay's log budget, and neither the relay nor the viewer falls over."""
    pytest.importorskip("nats")
    pytest.importorskip("cryptography")
    seconds = 1.5
    out = tmp_path / "a.json"
    assert main(["bench", "abuse", "--kinds", "nats_junk,nats_unsigned,nats_error", "--seconds", str(seconds), "--out", str(out)]) == 0
    results = {r["kind"]: r for r in json.loads(out.read_text())["results"]}
    assert set(results) == {"nats_junk", "nats_unsigned", "nats_error"}
    for kind, reason in (("nats_junk", "headers"), ("nats_unsigned", "signature"), ("nats_error", "kind")):
        r = results[kind]
        windows = math.ceil((seconds + r["relay_drain_s"] + 1.0) / 10) + 1     # flood and backlog; a window may straddle
        assert r["relay_alive"] and r["relay_healthy"], r
        assert r["viewer_alive"] and r["viewer_error"] is None, r
        assert r["viewer_frames"] + r["viewer_frames_catch_up"] > 0, r
        assert r["viewer_hash_failures"] == 0, r
        assert r["sent"] > 0 and r["dropped"][reason] > 0, r
        assert all(n == 0 for other, n in r["dropped"].items() if other != reason), r
        assert r["relay_log_lines"] <= windows * (5 + 1), r      # 5 lines per 10 s, then one "suppressed" summary
