"""``flatcloud bench abuse``'s NATS kinds: floods aimed at a relay through NATS (junk, unsigned frames, Error messages).

Each kind runs an origin with a signing key, a relay that verifies, a nats-server of its own and a viewer of the
relay, then floods the relay's subjects from another process and counts what the relay dropped, what its viewer
still got, and what the origin's tick cost."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

NATS_KINDS = ("nats_junk", "nats_unsigned", "nats_error")     # against a relay through NATS: --kinds names them
WEATHER = "bench"


def metric(text: str, name: str) -> float:
    found = re.search(rf"^{name} (\S+)$", text, re.MULTILINE)
    return float(found.group(1)) if found else float("nan")



AHEAD = 1000            # the flood's ticks start this far past the relay's newest: nothing real is displaced


SPREAD = 256            # ... and cycle through this many subjects (the stream keeps one message per subject)


DRAIN_LIMIT_S = 30.0    # how long a relay may take to work off a NATS flood's backlog before the counts are taken


DROP_REASONS = ("signature", "headers", "kind")


def _missed(applied: list[int]) -> int:
    """Ticks missing between the ticks a viewer applied, in order."""
    return sum(b - a - 1 for a, b in zip(applied, applied[1:]) if b > a)


def _origin_scrape(ops_port: int) -> tuple[float, float, float]:
    """(ticks so far, newest tick, monotonic time of the scrape) from the origin's ``/metrics``."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
    return metric(text, "flatcloud_ticks_total"), metric(text, "flatcloud_tick"), time.monotonic()


def _healthz(ops_port: int) -> tuple[int, int] | None:
    """(newest tick, epoch) from a relay's ``/healthz`` (``ok tick T epoch E viewers N``); None while it is not healthy."""
    try:
        text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/healthz", timeout=10).read().decode()
    except urllib.error.HTTPError:
        return None
    found = re.search(r"^ok tick (\d+) epoch (\d+)", text)
    return (int(found.group(1)), int(found.group(2))) if found else None


def _relay_metrics(ops_port: int) -> dict:
    """The relay's drop counters (per reason), slow-consumer drops and delta-chain gaps from its ``/metrics``."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
    dropped = {}
    for reason in DROP_REASONS:
        found = re.search(rf'^flatcloud_relay_dropped_total\{{reason="{reason}"\}} (\S+)$', text, re.MULTILINE)
        dropped[reason] = int(float(found.group(1))) if found else 0
    return {"dropped": dropped, "slow_consumer": metric(text, "flatcloud_relay_slow_consumer_drops_total"),
            "gaps": metric(text, "flatcloud_relay_gaps_total")}


def _nats_messages(kind: str, epoch: int, tick: int, frame: bytes, weather: str) -> list[tuple[str, bytes, dict | None]]:
    """The flood's messages (subject, payload, headers), cycled through: ticks ``tick .. tick + SPREAD - 1``."""
    from flatcloud.proto import messages
    from flatcloud.server.fanout.nats_stream import H_BASE, H_EPOCH, H_TICK, H_WEATHER, subject

    out: list[tuple[str, bytes, dict | None]] = []
    for t in range(tick, tick + SPREAD):
        if kind == "nats_junk":             # no headers, or none of ours
            out.append((subject(WEATHER, "atlas", "delta", t), b"junk %d" % t, {"X-Junk": "1"} if t % 2 else None))
        elif kind == "nats_unsigned":       # an origin delta's bytes, valid headers, no signature
            out.append((subject(WEATHER, "atlas", "delta", t), frame,
                        {H_EPOCH: str(epoch), H_TICK: str(t), H_BASE: str(t - 1), H_WEATHER: weather}))
        elif kind == "nats_error":          # Error{UNAUTHORIZED} where the keyframe goes, valid headers
            out.append((subject(WEATHER, "atlas", "key"), messages.encode(messages.Error(messages.ErrorCode.UNAUTHORIZED, "you are not welcome")),
                        {H_EPOCH: str(epoch), H_TICK: str(t), H_WEATHER: "0"}))
        else:
            raise ValueError(f"unknown NATS flood kind {kind!r} (known: {', '.join(NATS_KINDS)})")
    return out


async def flood_nats(url: str, kind: str, seconds: float, epoch: int, tick: int) -> dict:
    """The NATS flooder: connect, "ready" on stdout, then on "go" from stdin publish ``kind`` messages as fast as nats-py takes them."""
    import nats

    from flatcloud.server.fanout.nats_stream import H_WEATHER, subject

    nc = await nats.connect(url, name=f"flood-{kind}", allow_reconnect=False)
    error = None
    sent = 0
    try:
        frame, weather = b"", "0"
        if kind == "nats_unsigned":         # a real delta of the origin's to pass off (its signature left behind)
            got: asyncio.Future = asyncio.get_running_loop().create_future()

            async def keep(msg) -> None:
                if not got.done():
                    got.set_result((msg.data, dict(msg.headers or {})))
            sub = await nc.subscribe(subject(WEATHER, "atlas", "delta", "*"), cb=keep)
            frame, headers = await asyncio.wait_for(got, 30)
            await sub.unsubscribe()
            weather = headers.get(H_WEATHER, "0")
        flood = _nats_messages(kind, epoch, tick, frame, weather)
        print("ready", flush=True)
        await asyncio.to_thread(sys.stdin.readline)
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < seconds:
                subj, data, hdrs = flood[sent % SPREAD]
                await nc.publish(subj, data, headers=hdrs)
                sent += 1
                if sent % 1000 == 0:
                    await nc.flush()        # what the server took, not what sits in nats-py's buffer
            await nc.flush()
        except Exception as exc:            # the server cut us off, say
            error = f"{type(exc).__name__}: {exc}"
        elapsed = time.monotonic() - t0
    finally:
        await nc.close()
    return {"sent": sent, "sent_per_s": round(sent / elapsed, 1), "flood_error": error}


async def _relay_viewer(url: str, ticks: list[int], failure: list[str]) -> None:
    """The good viewer of a relay, on the atlas codec (the subjects the floods use); no token (the relay has none)."""
    from flatcloud.client.session import StreamViewer
    from flatcloud.proto import messages

    viewer = StreamViewer(url, name="good", codecs=(messages.Codec.ATLAS,))
    try:
        async for update in viewer.updates():
            ticks.append(update.tick if update.hash_ok else -1)
    except Exception as exc:                # a refusal (an Error that got through), a protocol error: the viewer is dead
        failure.append(f"{type(exc).__name__}: {exc}")


def _start(cmd: list[str], log_path: Path) -> subprocess.Popen:
    with open(log_path, "w") as log:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


async def _ports(what: str, port_file: Path, proc: subprocess.Popen, log_path: Path, timeout: float) -> list[int]:
    from flatcloud.core.ports import ServerDidNotStart, wait_for_port_file

    try:
        return await asyncio.to_thread(wait_for_port_file, port_file, proc, timeout)
    except ServerDidNotStart as exc:
        raise RuntimeError(f"the {what} did not start ({exc}); see {log_path}") from None


async def one_nats(kind: str, seconds: float, folder: Path) -> dict:
    """A nats-server, an origin publishing to it, a relay with a good viewer, and a flooder publishing ``kind`` on NATS."""
    from flatcloud.core.ports import stop_process
    from flatcloud.testing.nats import LocalNatsServer

    work = folder / kind
    work.mkdir(parents=True, exist_ok=True)
    signing: list[str] = []
    verify: list[str] = []
    if kind == "nats_unsigned":
        from flatcloud.server.fanout.signing import write_key_pair

        key, pub = write_key_pair(work, "origin")
        signing, verify = ["--nats-signing-key", str(key)], ["--nats-verify-key", str(pub)]
    nats_server = LocalNatsServer(work / "nats").start()
    procs: list[subprocess.Popen] = []
    flooder = None
    origin_log, relay_log = work / "origin.log", work / "relay.log"
    try:
        origin = _start([sys.executable, "-m", "flatcloud", "serve", "--port", "0", "--ops-port", "0", "--port-file", str(work / "origin.ports"),
                         "--nats", nats_server.url, "--weather", WEATHER, *signing], origin_log)
        procs.append(origin)
        _, origin_ops = await _ports("origin", work / "origin.ports", origin, origin_log, 120)
        relay = _start([sys.executable, "-m", "flatcloud", "relay", "--nats", nats_server.url, "--weather", WEATHER, "--port", "0",
                        "--ops-port", "0", "--port-file", str(work / "relay.ports"), *verify], relay_log)
        procs.append(relay)
        ws_port, ops_port = await _ports("relay", work / "relay.ports", relay, relay_log, 60)
        ticks: list[int] = []
        failure: list[str] = []
        good = asyncio.create_task(_relay_viewer(f"ws://127.0.0.1:{ws_port}", ticks, failure))
        deadline = time.monotonic() + 60
        while not ticks:
            if good.done() or relay.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the relay's viewer got no frame ({'; '.join(failure) or 'in 60 s'}); see {relay_log}")
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)                     # settle
        health = await asyncio.to_thread(_healthz, ops_port)
        if health is None:
            raise RuntimeError(f"the relay is not healthy before the flood; see {relay_log}")
        newest, epoch = health
        flooder = await asyncio.create_subprocess_exec(sys.executable, "-m", "flatcloud.bench.abuse", "--flood", kind, nats_server.url,
                                                       str(seconds), "--epoch", str(epoch), "--tick", str(newest + AHEAD),
                                                       stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
        assert flooder.stdin is not None and flooder.stdout is not None
        if (await asyncio.wait_for(flooder.stdout.readline(), 60)).strip() != b"ready":
            raise RuntimeError(f"the {kind} flooder did not connect")
        before = await asyncio.to_thread(_relay_metrics, ops_port)
        origin_before, _, t_origin = await asyncio.to_thread(_origin_scrape, origin_ops)
        log_offset = relay_log.stat().st_size
        first = len(ticks)
        t_go = time.monotonic()
        flooder.stdin.write(b"go\n")
        await flooder.stdin.drain()
        await asyncio.sleep(seconds)
        window_s = time.monotonic() - t_go
        window = ticks[first:]
        newest_seen = max((t for t in ticks if t >= 0), default=-1)
        origin_after, origin_tick, t_origin_after = await asyncio.to_thread(_origin_scrape, origin_ops)
        out, _ = await asyncio.wait_for(flooder.communicate(), 60)
        lines = out.decode().strip().splitlines()
        if flooder.returncode != 0 or not lines:
            raise RuntimeError(f"the {kind} flooder failed (exit code {flooder.returncode})")
        flood = json.loads(lines[-1])
        t_end = t_go + window_s                      # the relay works off what it had queued: until its drop counts
        after = await asyncio.to_thread(_relay_metrics, ops_port)     # stand still for a second (DRAIN_LIMIT_S at most)
        changed_at = time.monotonic()
        while time.monotonic() - changed_at < 1.0 and time.monotonic() - t_end < DRAIN_LIMIT_S:
            await asyncio.sleep(0.2)
            now = await asyncio.to_thread(_relay_metrics, ops_port)
            if now["dropped"] != after["dropped"]:
                after, changed_at = now, time.monotonic()
        drain_s = max(0.0, changed_at - t_end)
        catch_up = ticks[first + len(window):]
        life = list(ticks)                           # what the viewer applied over its whole life (hash failures: -1)
        healthy = await asyncio.to_thread(_healthz, ops_port) is not None
        relay_alive, viewer_alive = relay.poll() is None, not good.done()
        good.cancel()
        await asyncio.gather(good, return_exceptions=True)
    finally:
        if flooder is not None and flooder.returncode is None:
            flooder.kill()
            await flooder.wait()
        for proc in reversed(procs):
            stop_process(proc)
        nats_server.stop()
    with open(relay_log, "rb") as f:            # every line the relay logged from "go" to its end
        f.seek(log_offset)
        logged = f.read().decode(errors="replace").splitlines()
    dropped_lines = sum("dropped" in line for line in logged)
    suppressed_lines = sum("suppressed" in line for line in logged)
    applied = [t for t in window if t >= 0]
    missed = _missed(applied)
    served = len(applied) / window_s
    missed_after = _missed([t for t in window + catch_up if t >= 0]) - missed
    return {"kind": kind, "tick_hz": 20.0, "ticks_per_s": served, "tick_rate_fraction": served / 20.0,
            "origin_ticks_per_s": (origin_after - origin_before) / (t_origin_after - t_origin),
            "viewer_frames": len(window), "viewer_missed_ticks": missed, "viewer_hash_failures": life.count(-1),
            "viewer_lag_ticks": origin_tick - newest_seen, "viewer_frames_catch_up": len(catch_up),
            "viewer_missed_ticks_catch_up": missed_after, "relay_drain_s": round(drain_s, 2),
            "viewer_alive": viewer_alive, "viewer_error": failure[0] if failure else None,
            "relay_alive": relay_alive, "relay_healthy": healthy, "server_alive": relay_alive,
            "dropped": {r: after["dropped"][r] - before["dropped"][r] for r in DROP_REASONS},
            "slow_consumer_drops": after["slow_consumer"] - before["slow_consumer"], "gaps": after["gaps"] - before["gaps"],
            "relay_log_lines": dropped_lines + suppressed_lines, "relay_log_dropped_lines": dropped_lines,
            "relay_log_suppressed_lines": suppressed_lines, "relay_log_lines_all": len(logged), **flood}
