"""``flatcloud bench fanout``: what relays on NATS JetStream cost, and what the origin pays for them.

A nats-server (JetStream, a temporary store, a free loopback port), one
origin (``serve --nats``) and R relays run as processes; V sink viewers, in
one separate process, say hello to the relays (spread evenly) and read
frames without applying them (each frame is parsed for its send stamp).
For each codec in ``--codec`` (``atlas``, ``cells`` or ``both``: what the
sinks ask for; the origin publishes both codecs whichever the sinks take),
each R in ``--relays`` and V in ``--viewers``, over ``--seconds``:

* the origin's CPU per tick (user + system, from /proc) and the bytes it
  published per tick (what every relay received from NATS);
* each relay's CPU per tick and per viewer;
* end-to-end latency, origin tick stamp to frame read by the sink (same-host
  clocks), p50 and p99;
* the bytes each sink viewer read per tick (the codec's frames, as the relay forwards them);
* the frames the sinks read per second against what full delivery would be.

Prints a table and writes JSON.  Everything shares this machine's cores, so
past a few hundred viewers the sinks and relays compete with the origin for
CPU: the ``delivered`` column says when they no longer keep up.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write

WEATHER = "bench"
START_TIMEOUT_S = 60.0
CODECS = ("atlas", "cells")


def add_arguments(p) -> None:
    import argparse

    from flatcloud.commands import args as a

    p.add_argument("scene", nargs="?", help="scene (default: the built-in scene)")
    p.add_argument("--relays", type=a.integers(1, 16), default="1,2,4", help="relay counts to measure (default 1,2,4)")
    p.add_argument("--viewers", type=a.integers(1, 4096), default="64,256,1024", help="sink viewer counts (default 64,256,1024)")
    p.add_argument("--seconds", type=a.real(0, 600, lo_open=True), default=4.0, help="seconds measured per point (default 4)")
    p.add_argument("--codec", choices=(*CODECS, "both"), default="both",
                   help="the codec the sink viewers ask for (default both: each point once per codec)")
    p.add_argument("--out", default="out/bench/fanout.json", help="JSON output (default out/bench/fanout.json)")
    p.add_argument("--sink", nargs=3, metavar=("URLS", "N", "SECONDS"), help=argparse.SUPPRESS)
    p.set_defaults(run=run)


# -- the sink process -----------------------------------------------------------------------

async def _sink(urls: list[str], n: int, seconds: float, codec: str) -> None:
    """N viewers of ``codec`` over ``urls`` (round robin): hello, then read frames; the latencies of the measured window as JSON."""
    import websockets
    from websockets.asyncio.client import connect

    from flatcloud.proto import limits
    from flatcloud.proto import messages
    from flatcloud.proto.session import ViewerSession

    latencies: list[float] = []
    counts = {"frames": 0, "bytes": 0, "lost": 0}
    ready = [asyncio.Event() for _ in range(n)]
    window = {"on": False}
    frames = messages.FRAME_MESSAGES
    wanted = messages.Codec.CELLS if codec == "cells" else messages.Codec.ATLAS

    async def one(i):
        session = ViewerSession(viewer_name=f"sink{i}", codecs=(wanted,))
        try:
            async with connect(urls[i % len(urls)], compression=None, max_size=limits.MAX_FRAME_BYTES, ping_interval=None,
                               open_timeout=60, max_queue=4) as ws:
                for d in session.data_to_send():
                    await ws.send(d)
                async for data in ws:
                    now = time.time()
                    for e in session.receive(data):
                        if isinstance(e, messages.Welcome) and e.codec is not wanted:
                            raise RuntimeError(f"asked for the {codec} codec, welcomed with {e.codec.name}")
                        if isinstance(e, frames):
                            ready[i].set()
                            if window["on"]:
                                counts["frames"] += 1
                                counts["bytes"] += len(data)
                                if e.sent_at_us:
                                    latencies.append(now - e.sent_at_us * 1e-6)
                    if session.closed:
                        break
        except (OSError, TimeoutError, websockets.ConnectionClosed, websockets.InvalidHandshake):
            pass                      # the relay dropped it (keep-alive timeout of a starved sink) or never let it in
        counts["lost"] += 1
        ready[i].set()

    tasks = [asyncio.create_task(one(i)) for i in range(n)]
    try:
        await asyncio.wait_for(asyncio.gather(*(r.wait() for r in ready)), START_TIMEOUT_S)
    except TimeoutError:
        late = sum(not r.is_set() for r in ready)
        print(json.dumps({"failed": f"{late} of {n} viewers had no frame after {START_TIMEOUT_S:g} s"}), flush=True)
        return
    if counts["lost"]:
        print(json.dumps({"failed": f"{counts['lost']} of {n} viewers lost before the window opened"}), flush=True)
        return
    await asyncio.sleep(0.5)
    window["on"] = True
    print("ready", flush=True)
    await asyncio.sleep(seconds)
    window["on"] = False
    lost = counts["lost"]               # during the window (cancelling below counts none: they are cancelled)
    print("done", flush=True)          # the driver's figures cover the window, not the slow cancelling of many viewers
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    counts["lost"] = lost
    lat = sorted(latencies)
    pick = (lambda q: lat[min(len(lat) - 1, int(q * len(lat)))] if lat else float("nan"))
    print(json.dumps({**counts, "latency_p50_s": pick(0.5), "latency_p99_s": pick(0.99)}), flush=True)


# -- the driver ---------------------------------------------------------------------------------

def _metric(ops_port: int, name: str) -> float:
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise RuntimeError(f"{name} not in /metrics of port {ops_port}")


def _codec_bytes(ops_port: int) -> dict[str, float]:
    """A relay's frame bytes received per codec (``flatcloud_relay_codec_bytes_received_total{codec=...}``)."""
    import re
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
    pattern = re.compile(r'^flatcloud_relay_codec_bytes_received_total\{codec="(\w+)"\} (\S+)$')
    return {hit[1]: float(hit[2]) for hit in map(pattern.match, text.splitlines()) if hit}


def _cpu(pid: int) -> float:
    import psutil

    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def _start(folder: Path, name: str, *args: str) -> tuple[subprocess.Popen, list[int]]:
    from flatcloud.core.ports import wait_for_port_file

    port_file = folder / f"{name}.ports"
    log = open(folder / f"{name}.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "flatcloud", *args, "--port", "0", "--ops-port", "0", "--port-file", str(port_file)],
                            stdout=log, stderr=subprocess.STDOUT)
    return proc, wait_for_port_file(port_file, proc, START_TIMEOUT_S)


def _stop(proc: subprocess.Popen) -> None:
    from flatcloud.core.ports import stop_process

    stop_process(proc, 20)


def _measure(origin, relays, n: int, seconds: float, codec: str) -> dict:
    (opid, oports), rpids = origin, [(p.pid, ports) for p, ports in relays]
    urls = ",".join(f"ws://127.0.0.1:{ports[0]}" for _, ports in rpids)
    sink = subprocess.Popen([sys.executable, "-m", "flatcloud", "bench", "fanout", "--codec", codec, "--sink", urls, str(n), str(seconds)],
                            stdout=subprocess.PIPE, text=True)
    assert sink.stdout is not None
    try:
        line = sink.stdout.readline()
        if line.strip() != "ready":
            why = json.loads(line).get("failed", line.strip()) if line.startswith("{") else f"the sink process ended ({line.strip()!r})"
            raise RuntimeError(f"{n} viewers did not start: {why}")
        t0, ticks0, cpu0 = time.monotonic(), _metric(oports[1], "flatcloud_ticks_total"), _cpu(opid)
        rcpu0 = [_cpu(pid) for pid, _ in rpids]
        rbytes0 = _metric(rpids[0][1][1], "flatcloud_relay_bytes_received_total")
        cbytes0 = _codec_bytes(rpids[0][1][1])
        line = sink.stdout.readline()
        if line.strip() != "done":
            raise RuntimeError(f"the sink viewers did not finish ({n} viewers): {line.strip()!r}")
        ticks = _metric(oports[1], "flatcloud_ticks_total") - ticks0
        cpu = _cpu(opid) - cpu0
        rcpu = [_cpu(pid) - c for (pid, _), c in zip(rpids, rcpu0)]
        rbytes = _metric(rpids[0][1][1], "flatcloud_relay_bytes_received_total") - rbytes0
        cbytes = {c: b - cbytes0.get(c, 0.0) for c, b in _codec_bytes(rpids[0][1][1]).items()}
        wall = time.monotonic() - t0
        out = json.loads(sink.stdout.readline())
    finally:
        _stop(sink)
    ticks = max(ticks, 1)
    per_relay = n / len(rpids)
    return {
        "codec": codec, "relays": len(rpids), "viewers": n, "ticks": int(ticks), "tick_hz_measured": ticks / wall,
        "origin_cpu_ms_per_tick": cpu / ticks * 1e3,
        "published_bytes_per_tick": rbytes / ticks,
        "published_bytes_per_tick_by_codec": {c: b / ticks for c, b in sorted(cbytes.items())},
        "relay_cpu_ms_per_tick": [c / ticks * 1e3 for c in rcpu],
        "relay_cpu_us_per_viewer_tick": statistics.mean(c / ticks / per_relay * 1e6 for c in rcpu),
        "latency_p50_ms": out["latency_p50_s"] * 1e3, "latency_p99_ms": out["latency_p99_s"] * 1e3,
        "delivered": out["frames"] / max(1.0, n * ticks),
        "sink_bytes_per_tick": out["bytes"] / ticks, "viewers_lost": out["lost"],
    }


def run(args) -> int:
    if args.sink:
        urls, n, seconds = args.sink
        asyncio.run(_sink(urls.split(","), int(n), float(seconds), args.codec))
        return 0
    from flatcloud.core.errors import require_extra

    require_extra("relay", "nats")
    from flatcloud.testing.nats import LocalNatsServer
    from flatcloud.server.sim.scene import load_scene

    scene = load_scene(args.scene)
    relay_counts = [int(x) for x in args.relays.split(",")]
    viewer_counts = [int(x) for x in args.viewers.split(",")]
    codecs = CODECS if args.codec == "both" else (args.codec,)
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="flatcloud-fanout-") as tmp:
        folder = Path(tmp)
        with LocalNatsServer(folder / "nats") as nats:
            scene_args = [args.scene] if args.scene else []
            origin, oports = _start(folder, "origin", "serve", *scene_args, "--nats", nats.url, "--weather", WEATHER)
            try:
                print(f"origin: {scene.source}, {scene.nx}x{scene.ny}x{scene.nz} at {scene.tick_hz:g} Hz; nats-server {nats.url}; "
                      f"{args.seconds:g} s per point, sinks in one process")
                for r in relay_counts:
                    relays = [_start(folder, f"relay{i}-{r}", "relay", "--nats", nats.url, "--weather", WEATHER,
                                     "--max-viewers", "100000", "--max-per-ip", "100000") for i in range(r)]
                    try:
                        for codec in codecs:
                            for n in viewer_counts:
                                try:
                                    res = _measure((origin.pid, oports), relays, n, args.seconds, codec)
                                except RuntimeError as exc:     # one point the machine could not hold: say so, go on
                                    results.append({"codec": codec, "relays": r, "viewers": n, "failed": str(exc)})
                                    print(f"  {codec}: {r} relays, {n} viewers: failed: {exc}", flush=True)
                                    continue
                                results.append(res)
                                print(f"  {codec}: {r} relays, {n} viewers: origin {res['origin_cpu_ms_per_tick']:.2f} ms/tick, "
                                      f"delivered {res['delivered'] * 100:.0f} %", flush=True)
                    finally:
                        for p, _ in relays:
                            _stop(p)
            finally:
                _stop(origin)
    print()
    results.sort(key=lambda r: (CODECS.index(r["codec"]), r["relays"], r["viewers"]))
    _print_table(["codec", "relays", "viewers", "ticks", "Hz", "origin CPU ms/tick", "published B/tick", "of it atlas/cells",
                  "relay CPU ms/tick (each)",
                  "relay CPU us/viewer/tick", "sent B/viewer/tick", "latency p50 ms", "p99 ms", "delivered"],
                 [[r["codec"], r["relays"], r["viewers"], r["ticks"], f"{r['tick_hz_measured']:.1f}", f"{r['origin_cpu_ms_per_tick']:.2f}",
                   f"{r['published_bytes_per_tick']:.0f}",
                   "/".join(f"{r['published_bytes_per_tick_by_codec'].get(c, 0):.0f}" for c in ("atlas", "cells")),
                   "/".join(f"{c:.1f}" for c in r["relay_cpu_ms_per_tick"]),
                   f"{r['relay_cpu_us_per_viewer_tick']:.1f}", f"{r['sink_bytes_per_tick'] / r['viewers']:.0f}", f"{r['latency_p50_ms']:.1f}", f"{r['latency_p99_ms']:.1f}",
                   f"{r['delivered'] * 100:.0f} %" + (f" ({r['viewers_lost']} lost)" if r["viewers_lost"] else "")]
                  if "failed" not in r else [r["codec"], r["relays"], r["viewers"], *["-"] * 10, f"failed: {r['failed']}"]
                  for r in results])
    report = {"benchmark": "fanout", "scene": scene.source, "tick_hz": scene.tick_hz, "seconds": args.seconds, "codecs": list(codecs),
              "results": results}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0
