"""``flatcloud bench abuse``: one hostile connection against a live daemon, one flood kind at a time.

For each flood kind a fresh ``flatcloud serve`` (viewer and admin tokens,
operations port) is started; a good viewer connects, then a flooder in a
separate process sends one kind of message as fast as its socket takes it
(and reads everything the server sends, so keep-alive stays happy) for
``--seconds``.  Measured over the flood window: the server's tick rate (from
``/metrics``) as a fraction of the scene's tick_hz, the ticks the good viewer
missed (gaps in the ticks it applied), how many messages the flooder got
through and how the server ended it.  ``none`` is the same run without a
flooder, the baseline.

Kinds: ``ping`` (protocol Pings), ``ws_ping`` (WebSocket ping control frames,
which the WebSocket layer answers by itself), ``keyframe`` (KeyframeRequests),
``refused_change`` (WeatherChanges with a wrong admin token), ``change``
(valid admin changes), ``bad_change`` (admin changes that fail validation).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

KINDS = ("none", "ping", "ws_ping", "keyframe", "refused_change", "change", "bad_change")
VIEWER_TOKEN = "bench-viewer-token-0123456789"
ADMIN_TOKEN = "bench-admin-token-0123456789"


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--kinds", default=",".join(KINDS), help=f"flood kinds, comma-separated (default: {','.join(KINDS)})")
    p.add_argument("--seconds", type=a.real(0.5, 600), default=5.0, help="length of each flood, 0.5..600 (default 5)")
    p.add_argument("--out", default="out/bench/abuse.json", help="JSON results (default out/bench/abuse.json)")
    p.set_defaults(run=run)


def _metric(text: str, name: str) -> float:
    m = re.search(rf"^{name} (\S+)$", text, re.MULTILINE)
    return float(m.group(1)) if m else float("nan")


def _scrape(ops_port: int) -> tuple[float, float]:
    """(ticks so far, monotonic time of the scrape)."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
    return _metric(text, "flatcloud_ticks_total"), time.monotonic()


def _message(kind: str, n: int) -> bytes:
    from flatcloud.proto import messages as m

    if kind in ("ping", "ws_ping"):
        return m.encode(m.Ping(n, 0))
    if kind == "keyframe":
        return m.encode(m.KeyframeRequest("bench flood"))
    if kind == "refused_change":
        return m.encode(m.WeatherChange("wrong-admin-token", n, json.dumps({"wind": [0, 1]})))
    if kind == "change":
        return m.encode(m.WeatherChange(ADMIN_TOKEN, n, json.dumps({"wind": [0, (n % 3) * 0.5]})))
    if kind == "bad_change":
        return m.encode(m.WeatherChange(ADMIN_TOKEN, n, json.dumps({"wind": "strong"})))
    raise ValueError(f"unknown flood kind {kind!r} (known: {', '.join(KINDS[1:])})")


async def _flood(url: str, kind: str, seconds: float) -> dict:
    """The flooder: Hello, "ready" on stdout, then on "go" from stdin ``kind`` messages as fast as the socket takes them."""
    import websockets
    from websockets.asyncio.client import connect

    from flatcloud.proto import limits
    from flatcloud.proto import messages as m

    sent = received = 0
    closed_by_server = None
    error: dict | None = None                       # the last Error frame the server sent
    async with connect(url, compression=None, max_size=limits.MAX_FRAME_BYTES, open_timeout=10) as ws:
        await ws.send(m.encode(m.Hello(m.PROTOCOL_VERSION, VIEWER_TOKEN, f"flood-{kind}")))
        print("ready", flush=True)
        await asyncio.to_thread(sys.stdin.readline)
        t0 = time.monotonic()

        async def reader():
            nonlocal received, error
            try:
                async for data in ws:
                    received += 1
                    msg = m.decode(data)
                    if isinstance(msg, m.Error):
                        error = {"code": msg.code.name, "message": msg.message}
            except websockets.ConnectionClosed:
                pass

        reading = asyncio.create_task(reader())
        try:
            while time.monotonic() - t0 < seconds:
                if kind == "ws_ping":
                    await ws.ping()             # the pong is not awaited: as fast as the socket takes them
                else:
                    await ws.send(_message(kind, sent))
                sent += 1
                if sent % 64 == 0:
                    await asyncio.sleep(0)      # let the reader run
        except websockets.ConnectionClosed as exc:
            closed_by_server = f"{exc.rcvd.code} {exc.rcvd.reason}" if exc.rcvd else "no close frame"
            await asyncio.wait([reading], timeout=10)   # what the server sent before it closed: its Error
        reading.cancel()
        await asyncio.gather(reading, return_exceptions=True)
    return {"sent": sent, "received": received, "closed_by_server": closed_by_server, "error": error,
            "closed_after_s": round(time.monotonic() - t0, 3) if closed_by_server else None}


async def _good_viewer(url: str, ticks: list[int]) -> None:
    from flatcloud.client.session import StreamViewer

    viewer = StreamViewer(url, name="good", token=VIEWER_TOKEN)
    async for update in viewer.updates():
        ticks.append(update.tick if update.hash_ok else -1)


async def _one(kind: str, seconds: float, folder: Path) -> dict:
    tokens = folder / "tokens.toml"
    tokens.write_text(f'viewer = ["{VIEWER_TOKEN}"]\nadmin = ["{ADMIN_TOKEN}"]\n')
    ports = folder / f"ports-{kind}"
    log = open(folder / f"server-{kind}.log", "w")
    server = subprocess.Popen([sys.executable, "-m", "flatcloud", "serve", "--port", "0", "--ops-port", "0", "--port-file", str(ports),
                               "--token-file", str(tokens)], stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while not ports.exists():
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the daemon did not start; see {log.name}")
            await asyncio.sleep(0.05)
        ws_port, ops_port = (int(p) for p in ports.read_text().split())
        url = f"ws://127.0.0.1:{ws_port}"
        ticks: list[int] = []
        good = asyncio.create_task(_good_viewer(url, ticks))
        while not ticks:
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)                     # settle
        before, t_before = await asyncio.to_thread(_scrape, ops_port)
        first = len(ticks)
        flood = {}
        if kind == "none":
            await asyncio.sleep(seconds)
        else:
            proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "flatcloud.bench.abuse", "--flood", kind, url, str(seconds),
                                                        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
            assert proc.stdin is not None and proc.stdout is not None
            if (await proc.stdout.readline()).strip() != b"ready":
                raise RuntimeError(f"the {kind} flooder did not connect")
            before, t_before = await asyncio.to_thread(_scrape, ops_port)
            first = len(ticks)
            proc.stdin.write(b"go\n")
            await proc.stdin.drain()
            await asyncio.sleep(seconds)
        after, t_after = await asyncio.to_thread(_scrape, ops_port)
        window = ticks[first:]
        if kind != "none":
            out, _ = await proc.communicate()
            lines = out.decode().strip().splitlines()
            if proc.returncode != 0 or not lines:
                raise RuntimeError(f"the {kind} flooder failed (exit code {proc.returncode})")
            flood = json.loads(lines[-1])
        good.cancel()           # a locked-out viewer never yields again: do not wait for it
        await asyncio.gather(good, return_exceptions=True)
        alive = server.poll() is None
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()
    rate = (after - before) / (t_after - t_before)
    applied = [t for t in window if t >= 0]
    missed = sum(b - a - 1 for a, b in zip(applied, applied[1:]) if b > a)
    return {"kind": kind, "tick_hz": 20.0, "ticks_per_s": rate, "tick_rate_fraction": rate / 20.0, "viewer_frames": len(window),
            "viewer_missed_ticks": missed, "viewer_hash_failures": len(window) - len(applied), "server_alive": alive, **flood}


def run(args) -> int:
    from flatcloud.bench.sim import _print_table

    kinds = [k for k in args.kinds.split(",") if k]
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        print(f"bench abuse: unknown kind(s) {', '.join(unknown)} (known: {', '.join(KINDS)})", file=sys.stderr)
        return 2
    results = []
    with tempfile.TemporaryDirectory(prefix="flatcloud-abuse-") as tmp:
        for kind in kinds:
            results.append(asyncio.run(_one(kind, args.seconds, Path(tmp))))
            r = results[-1]
            print(f"{kind}: {r['ticks_per_s']:.1f} ticks/s, viewer missed {r['viewer_missed_ticks']}", file=sys.stderr)
    _print_table(["flood", "ticks/s", "of tick_hz", "viewer frames", "missed", "flood msgs sent", "closed by server after"],
                 [[r["kind"], f"{r['ticks_per_s']:.1f}", f"{100 * r['tick_rate_fraction']:.0f} %", r["viewer_frames"], r["viewer_missed_ticks"],
                   r.get("sent", "-"), f"{r['closed_after_s']} s ({r['closed_by_server']})" if r.get("closed_by_server") else "not closed"]
                  for r in results])
    worst = min(r["tick_rate_fraction"] for r in results)
    print(f"\nworst tick rate under one flooding connection: {100 * worst:.0f} % of tick_hz; "
          f"good viewer missed {max(r['viewer_missed_ticks'] for r in results)} ticks at most")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"seconds": args.seconds, "median_fraction": statistics.median(r["tick_rate_fraction"] for r in results),
                               "results": results}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":      # the flooder's own process: python -m flatcloud.bench.abuse --flood KIND URL SECONDS
    p = argparse.ArgumentParser(prog="flatcloud.bench.abuse")
    p.add_argument("--flood", required=True, choices=KINDS[1:])
    p.add_argument("url")
    p.add_argument("seconds", type=float)
    a = p.parse_args()
    print(json.dumps(asyncio.run(_flood(a.url, a.flood, a.seconds))))
