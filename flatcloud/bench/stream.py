"""``flatcloud bench stream``: what streaming costs, in bytes and in server CPU.

1. Codec, offline, on the scene's own atlases after a warm-up: keyframe and
   steady-state delta sizes against the raw atlas, and encode/decode
   throughput (raw atlas MB per second) per zstd level.
2. The service with 1, 8, 32 and 64 viewers, in one run: the viewers live in
   one separate process that only reads frames (so their CPU is not the
   server's); the server's CPU time per tick, and its encode time per tick,
   which must stay flat as viewers grow (one encode per tick, shared).

Medians throughout.  Prints tables and writes JSON.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flatcloud.bench.sim import _print_table
from flatcloud.files import atomic_write


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("scene", nargs="?", help="scene (default: the built-in scene)")
    p.add_argument("--viewers", type=a.integers(1, 4096), default="1,8,32,64", help="viewer counts to measure (default 1,8,32,64)")
    p.add_argument("--levels", type=a.integers(-7, 22), default="1,3,9", help="zstd levels for the codec table (default 1,3,9)")
    p.add_argument("--warmup", type=a.ticks, default=60, help="ticks before measuring (default 60)")
    p.add_argument("--ticks", type=a.integer(1, a.MAX_TICKS), default=100, help="ticks measured in the codec table (default 100)")
    p.add_argument("--seconds", type=a.real(0, 1e6, lo_open=True), default=4.0, help="seconds measured per viewer count (default 4)")
    p.add_argument("--out", default="out/bench/stream.json", help="JSON output (default out/bench/stream.json)")
    p.add_argument("--sink", nargs=3, metavar=("URL", "N", "SECONDS"), help=argparse_hidden())
    p.set_defaults(run=run)


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


def codec_table(scene, levels, warmup: int, ticks: int) -> list[dict]:
    from flatcloud.proto.delta import Compressor, apply_delta, atlas_bytes, decode_keyframe
    from flatcloud.server.pipeline import Pipeline

    pipe = Pipeline(scene)
    pipe.step(warmup)
    atlases = [pipe.atlas()]
    for _ in range(ticks):
        pipe.step()
        atlases.append(pipe.atlas())
    layout, raw = scene.layout, atlas_bytes(scene.layout)
    rows = []
    for level in levels:
        c = Compressor(level)
        d_sizes, enc_s, dec_s, k_sizes, kenc_s, kdec_s, changed = [], [], [], [], [], [], []
        for base, new in zip(atlases, atlases[1:]):
            t0 = time.perf_counter()
            tiles, payload = c.delta(base, new, layout)
            enc_s.append(time.perf_counter() - t0)
            replica = base.copy()
            t0 = time.perf_counter()
            apply_delta(replica, layout, tiles, payload)
            dec_s.append(time.perf_counter() - t0)
            assert np.array_equal(replica, new)
            d_sizes.append(len(payload))
            changed.append(len(tiles))
            t0 = time.perf_counter()
            key = c.keyframe(new)
            kenc_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            decode_keyframe(key, layout)
            kdec_s.append(time.perf_counter() - t0)
            k_sizes.append(len(key))
        med = statistics.median
        rows.append({
            "zstd_level": level, "raw_atlas_bytes": raw, "keyframe_bytes": med(k_sizes), "delta_bytes": med(d_sizes),
            "delta_ratio": raw / med(d_sizes), "keyframe_ratio": raw / med(k_sizes), "tiles_changed": med(changed), "tiles": layout.nz,
            "delta_encode_mbs": raw / med(enc_s) / 1e6, "delta_decode_mbs": raw / med(dec_s) / 1e6,
            "keyframe_encode_mbs": raw / med(kenc_s) / 1e6, "keyframe_decode_mbs": raw / med(kdec_s) / 1e6,
        })
    return rows


async def _sink(url: str, n: int, seconds: float) -> None:
    """N connections that say hello and read frames without decoding them."""
    from websockets.asyncio.client import connect

    from flatcloud.proto import limits
    from flatcloud.proto import messages as m

    async def one(i):
        received = 0
        async with connect(url, compression=None, max_size=limits.MAX_FRAME_BYTES, ping_interval=None, open_timeout=30) as ws:
            await ws.send(m.encode(m.Hello(m.PROTOCOL_VERSION, "", f"sink{i}")))
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    received += len(await asyncio.wait_for(ws.recv(), max(0.01, end - time.monotonic())))
                except TimeoutError:
                    break
        return received

    totals = await asyncio.gather(*(one(i) for i in range(n)))
    print(json.dumps({"bytes": sum(totals)}))


async def _measure_viewers(scene, n: int, seconds: float) -> dict:
    from flatcloud.server.service import WeatherService

    async with WeatherService(scene, port=0) as svc:
        sink = await asyncio.create_subprocess_exec(sys.executable, "-m", "flatcloud", "bench", "stream", "--sink", svc.url, str(n),
                                                    str(seconds + 30), stdout=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while len(svc.viewers) < n or any(v.baseline is None for v in svc.viewers):
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {len(svc.viewers)} of {n} viewers connected")
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)
        cpu0, tick0, enc0 = time.process_time(), svc.tick, svc.encoder.stats.encode_s
        d0, k0 = svc.encoder.stats.deltas, svc.encoder.stats.keyframes
        sent0 = sum(v.bytes_sent for v in svc.viewers)
        await asyncio.sleep(seconds)
        ticks = svc.tick - tick0
        result = {
            "viewers": n, "ticks": ticks,
            "server_cpu_ms_per_tick": (time.process_time() - cpu0) / ticks * 1e3,
            "encode_ms_per_tick": (svc.encoder.stats.encode_s - enc0) / ticks * 1e3,
            "encodes_per_tick": (svc.encoder.stats.deltas - d0 + svc.encoder.stats.keyframes - k0) / ticks,
            "bytes_sent_per_tick": (sum(v.bytes_sent for v in svc.viewers) - sent0) / ticks,
            "skipped": sum(v.skipped for v in svc.viewers),
            "tick_ms_median": statistics.median(svc.stats.tick_s[-ticks:]) * 1e3,
        }
        sink.kill()
        await sink.wait()
    return result


def run(args) -> int:
    if args.sink:
        url, n, seconds = args.sink
        asyncio.run(_sink(url, int(n), float(seconds)))
        return 0
    from flatcloud.server.scene import load_scene

    scene = load_scene(args.scene)
    levels = [int(x) for x in args.levels.split(",")]
    print(f"codec on {scene.source}, {scene.nx}x{scene.ny}x{scene.nz} {scene.atlas_bits}-bit, after {args.warmup} ticks, {args.ticks} ticks measured:")
    codec = codec_table(scene, levels, args.warmup, args.ticks)
    _print_table(["zstd", "raw B", "keyframe B", "delta B", "raw/delta", "tiles changed", "delta enc MB/s", "delta dec MB/s",
                  "key enc MB/s", "key dec MB/s"],
                 [[r["zstd_level"], r["raw_atlas_bytes"], f"{r['keyframe_bytes']:.0f}", f"{r['delta_bytes']:.0f}", f"{r['delta_ratio']:.1f}x",
                   f"{r['tiles_changed']:.0f}/{r['tiles']}", f"{r['delta_encode_mbs']:.0f}", f"{r['delta_decode_mbs']:.0f}",
                   f"{r['keyframe_encode_mbs']:.0f}", f"{r['keyframe_decode_mbs']:.0f}"] for r in codec])
    counts = [int(x) for x in args.viewers.split(",")]
    print(f"\nservice at {scene.tick_hz:g} Hz, viewers in a separate process, {args.seconds:g} s each:")
    service = [asyncio.run(_measure_viewers(scene, n, args.seconds)) for n in counts]
    _print_table(["viewers", "ticks", "server CPU ms/tick", "encode ms/tick", "encodes/tick", "sent B/tick", "skipped"],
                 [[r["viewers"], r["ticks"], f"{r['server_cpu_ms_per_tick']:.2f}", f"{r['encode_ms_per_tick']:.3f}",
                   f"{r['encodes_per_tick']:.2f}", f"{r['bytes_sent_per_tick']:.0f}", r["skipped"]] for r in service])
    report = {"benchmark": "stream", "scene": scene.source, "codec": codec, "service": service}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0
