"""``flatcloud bench stream``: what streaming costs, in bytes and in server CPU, with both codecs.

Runs on each scene given (default: ``server/scenes/sky.toml`` and the built-in scene, in one run):

1. Codec, offline, on the scene's own atlases after a warm-up: keyframe and
   steady-state delta sizes against the raw atlas, and encode/decode
   throughput (raw atlas MB per second) per zstd level (the atlas codec).
2. Atlas codec against cell codec, offline, on the same ticks: frame bytes per
   viewer per tick, keyframe bytes, the server's encode ms per tick, the
   viewer's decode (+ smoothing, NumPy, + hash) ms per tick, and how close the
   cell frames come to the entropy of as many independent flips.  Every cell
   replica is checked against the server's atlas.
3. The service with 1, 8, 32 and 64 viewers of the atlas codec and 1, 16 and
   64 of the cell codec: the viewers live in one separate process that only
   reads frames (so their CPU is not the server's); the server's CPU time per
   tick, its encode time per tick, which must stay flat as viewers grow (one
   encode per tick, shared), and the bytes sent per tick.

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
from typing import TYPE_CHECKING

import numpy as np

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write

if TYPE_CHECKING:
    from flatcloud.proto import messages
    from flatcloud.server.encode.ring import Encoded


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("scenes", nargs="*", help="scenes (default: server/scenes/sky.toml and the built-in scene)")
    p.add_argument("--viewers", type=a.integers(1, 4096), default="1,8,32,64", help="atlas-codec viewer counts (default 1,8,32,64)")
    p.add_argument("--cell-viewers", type=a.integers(1, 4096), default="1,16,64", help="cell-codec viewer counts (default 1,16,64)")
    p.add_argument("--levels", type=a.integers(-7, 22), default="1,3,9", help="zstd levels for the codec table (default 1,3,9)")
    p.add_argument("--warmup", type=a.ticks, default=60, help="ticks before measuring (default 60)")
    p.add_argument("--ticks", type=a.integer(1, a.MAX_TICKS), default=100, help="ticks measured in the codec table (default 100)")
    p.add_argument("--seconds", type=a.real(0, 1e6, lo_open=True), default=4.0, help="seconds measured per viewer count (default 4)")
    p.add_argument("--out", default="out/bench/stream.json", help="JSON output (default out/bench/stream.json)")
    p.add_argument("--sink", nargs=4, metavar=("URL", "N", "SECONDS", "CODEC"), help=argparse_hidden())
    p.set_defaults(run=run)


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


def codec_table(scene, levels, warmup: int, ticks: int) -> list[dict]:
    from flatcloud.proto.delta import Compressor, apply_delta, atlas_bytes, decode_keyframe
    from flatcloud.server.sim.pipeline import Pipeline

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


def codec_comparison(scene, warmup: int, ticks: int, level: int = 1) -> dict:
    """Both codecs on the same ticks, as the service encodes them (whole frames, one viewer one tick behind)."""
    from flatcloud.bench.cell_payloads import flip_entropy_bytes
    from flatcloud.client.cell_replica import CellReplica
    from flatcloud.client.replica import AtlasReplica
    from flatcloud.proto.cells import shift_plane
    from flatcloud.server.encode.cell_encoder import CellEncoder
    from flatcloud.server.encode.encoder import DeltaEncoder
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.serve.core import step_rule
    from flatcloud.server.serve.service import WeatherService

    pipe = Pipeline(scene)
    pipe.step(warmup)
    svc = WeatherService(scene)            # never started: its summary and step rule only
    atlas_enc = DeltaEncoder(scene.layout, level)
    cell_enc = CellEncoder(scene.shape, pipe.atlas().nbytes, level, window=64)
    rule = step_rule(scene)
    summary = svc.summary(scene, cells=True)
    atlas_rep, cell_rep = AtlasReplica(scene.layout), CellReplica(scene.layout, summary)
    rows: dict[str, list[float]] = {k: [] for k in ("atlas_bytes", "cell_bytes", "atlas_encode_ms", "cell_encode_ms", "atlas_decode_ms", "cell_decode_ms",
                            "flips", "entropy_bytes")}
    keys = {}
    prev_plane = None
    for n in range(ticks + scene.smoothing.frames + 3 * scene.smoothing.spread + 1):
        if n:
            pipe.step()
        atlas, plane = pipe.atlas(), pipe.cld_plane()
        t0 = time.perf_counter()
        atlas_enc.push(pipe.tick, atlas)
        atlas_ms = (time.perf_counter() - t0) * 1e3
        shifts = scene.wind_shifts(pipe.tick - 1) if "wind" in summary.effects else np.zeros(scene.nz, np.int32)
        e0 = cell_enc.stats.encode_s
        digest = atlas_enc.digest(pipe.tick)
        assert digest is not None, "the atlas encoder holds the tick just pushed"
        cell_enc.push(pipe.tick, plane, shifts, rule, 0, digest)
        cell_ms = (cell_enc.stats.encode_s - e0) * 1e3
        if cell_rep.tick is None:
            enc = cell_enc.frame_for(None)
            if enc is None:
                prev_plane = plane
                continue
            keys = {"cell_keyframe_bytes": len(enc.data), "atlas_keyframe_bytes": len(_sent(atlas_enc.frame_for(None)))}
            assert cell_rep.apply(_cell_frame(enc)).hash_ok and atlas_rep.apply(_atlas_frame(atlas_enc.frame_for(None))).hash_ok
            prev_plane = plane
            continue
        a_frame, c_frame = atlas_enc.frame_for(atlas_rep.tick), cell_enc.frame_for(cell_rep.tick)
        t0 = time.perf_counter()
        ok_a = atlas_rep.apply(_atlas_frame(a_frame)).hash_ok
        rows["atlas_decode_ms"].append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        ok_c = cell_rep.apply(_cell_frame(c_frame)).hash_ok
        rows["cell_decode_ms"].append((time.perf_counter() - t0) * 1e3)
        if not (ok_a and ok_c and np.array_equal(cell_rep.atlas, atlas)):
            raise RuntimeError(f"tick {pipe.tick}: a replica does not match the server's atlas")
        assert prev_plane is not None, "the keyframe's tick set it"
        flips = int(np.unpackbits((shift_plane(prev_plane, shifts, scene.nx) ^ plane).view(np.uint8)).sum())
        prev_plane = plane
        rows["atlas_bytes"].append(len(_sent(a_frame)))
        rows["cell_bytes"].append(len(_sent(c_frame)))
        rows["atlas_encode_ms"].append(atlas_ms)
        rows["cell_encode_ms"].append(cell_ms)
        rows["flips"].append(flips)
        rows["entropy_bytes"].append(flip_entropy_bytes(scene.cells, flips))
    med = {k: statistics.median(v) for k, v in rows.items()}
    return {"scene": scene.source, "size": list(scene.size), "bits": scene.atlas_bits, "ticks": len(rows["cell_bytes"]), **med, **keys,
            "atlas_over_cell": med["atlas_bytes"] / med["cell_bytes"], "cell_over_entropy": med["cell_bytes"] / med["entropy_bytes"]}


def _sent(enc: Encoded | None) -> bytes:
    """The bytes of a frame an encoder made for a replica (one that is behind: there is one)."""
    if enc is None:
        raise RuntimeError("the encoder had no frame for a replica behind it")
    return enc.data


def _atlas_frame(enc: Encoded | None) -> messages.Keyframe | messages.Delta:
    from flatcloud.proto import messages

    msg = messages.decode(_sent(enc))
    if not isinstance(msg, (messages.Keyframe, messages.Delta)):
        raise RuntimeError(f"the atlas encoder made a {type(msg).__name__}")
    return msg


def _cell_frame(enc: Encoded | None) -> messages.CellKeyframe | messages.CellDelta:
    from flatcloud.proto import messages

    msg = messages.decode(_sent(enc))
    if not isinstance(msg, (messages.CellKeyframe, messages.CellDelta)):
        raise RuntimeError(f"the cell encoder made a {type(msg).__name__}")
    return msg


async def _sink(url: str, n: int, seconds: float, codec: str = "atlas") -> None:
    """N connections that say hello (listing ``codec``; "v1": none) and read frames without decoding them."""
    from websockets.asyncio.client import connect

    from flatcloud.proto import limits
    from flatcloud.proto import messages

    async def one(i):
        received = 0
        async with connect(url, compression=None, max_size=limits.MAX_FRAME_BYTES, ping_interval=None, open_timeout=30) as ws:
            codecs = {"atlas": (messages.Codec.ATLAS,), "cells": (messages.Codec.CELLS,)}.get(codec, ())
            await ws.send(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "", f"sink{i}", codecs)))
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    received += len(await asyncio.wait_for(ws.recv(), max(0.01, end - time.monotonic())))
                except TimeoutError:
                    break
        return received

    totals = await asyncio.gather(*(one(i) for i in range(n)))
    print(json.dumps({"bytes": sum(totals)}))


async def _measure_viewers(scene, n: int, seconds: float, codec: str = "atlas") -> dict:
    from flatcloud.server.serve.service import WeatherService

    async with WeatherService(scene, port=0, max_per_ip=max(16, n), max_viewers=max(256, n)) as svc:   # one address, n viewers
        sink = await asyncio.create_subprocess_exec(sys.executable, "-m", "flatcloud", "bench", "stream", "--sink", svc.url, str(n),
                                                    str(seconds + 30), codec, stdout=subprocess.PIPE)
        encoder = svc.cells if codec == "cells" else svc.encoder
        if encoder is None:
            raise RuntimeError(f"{scene.source}: the service runs no cell encoder (it refused the cell codec for this scene)")
        deadline = time.monotonic() + 60
        while len(svc.viewers) < n or any(v.baseline is None for v in svc.viewers):
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {len(svc.viewers)} of {n} viewers connected")
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)
        cpu0, tick0, enc0 = time.process_time(), svc.tick, encoder.stats.encode_s
        d0, k0 = encoder.stats.deltas, encoder.stats.keyframes
        sent0 = sum(v.bytes_sent for v in svc.viewers)
        await asyncio.sleep(seconds)
        ticks = svc.tick - tick0
        result = {
            "codec": codec, "viewers": n, "ticks": ticks,
            "server_cpu_ms_per_tick": (time.process_time() - cpu0) / ticks * 1e3,
            "encode_ms_per_tick": (encoder.stats.encode_s - enc0) / ticks * 1e3,
            "encodes_per_tick": (encoder.stats.deltas - d0 + encoder.stats.keyframes - k0) / ticks,
            "bytes_sent_per_tick": (sum(v.bytes_sent for v in svc.viewers) - sent0) / ticks,
            "skipped": sum(v.skipped for v in svc.viewers),
            "tick_ms_median": statistics.median(svc.stats.tick_s[-ticks:]) * 1e3,
        }
        sink.kill()
        await sink.wait()
    return result


SKY = Path(__file__).resolve().parents[2] / "server" / "scenes" / "sky.toml"


def run(args) -> int:
    if args.sink:
        url, n, seconds, codec = args.sink
        asyncio.run(_sink(url, int(n), float(seconds), codec))
        return 0
    from flatcloud.server.sim.scene import load_scene

    scenes = [load_scene(p) for p in args.scenes] if args.scenes else [load_scene(SKY), load_scene(None)]
    levels = [int(x) for x in args.levels.split(",")]
    results: list[dict] = []
    report = {"benchmark": "stream", "scenes": results}
    for scene in scenes:
        results.append(_one_scene(scene, args, levels))
    comparison = [r["codecs"] for r in results]
    print("\nsummary, per viewer per tick (frame bytes):")
    _print_table(["scene", "atlas B", "cell B", "atlas / cell", "cell / flip entropy"],
                 [[c["scene"], f"{c['atlas_bytes']:.0f}", f"{c['cell_bytes']:.0f}", f"{c['atlas_over_cell']:.1f}x",
                   f"{c['cell_over_entropy']:.2f}"] for c in comparison])
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0


def _one_scene(scene, args, levels) -> dict:
    print(f"\n== {scene.source}, {scene.nx}x{scene.ny}x{scene.nz} {scene.atlas_bits}-bit, after {args.warmup} ticks, "
          f"{args.ticks} ticks measured")
    print("atlas codec per zstd level:")
    codec = codec_table(scene, levels, args.warmup, args.ticks)
    _print_table(["zstd", "raw B", "keyframe B", "delta B", "raw/delta", "tiles changed", "delta enc MB/s", "delta dec MB/s",
                  "key enc MB/s", "key dec MB/s"],
                 [[r["zstd_level"], r["raw_atlas_bytes"], f"{r['keyframe_bytes']:.0f}", f"{r['delta_bytes']:.0f}", f"{r['delta_ratio']:.1f}x",
                   f"{r['tiles_changed']:.0f}/{r['tiles']}", f"{r['delta_encode_mbs']:.0f}", f"{r['delta_decode_mbs']:.0f}",
                   f"{r['keyframe_encode_mbs']:.0f}", f"{r['keyframe_decode_mbs']:.0f}"] for r in codec])
    print("\natlas codec against cell codec (zstd 1; frames as sent, one viewer one tick behind; decode = NumPy viewer):")
    both = codec_comparison(scene, args.warmup, args.ticks)
    _print_table(["codec", "B per tick", "keyframe B", "server encode ms/tick", "viewer decode ms/tick"],
                 [["atlas", f"{both['atlas_bytes']:.0f}", both["atlas_keyframe_bytes"], f"{both['atlas_encode_ms']:.2f}",
                   f"{both['atlas_decode_ms']:.2f}"],
                  ["cells", f"{both['cell_bytes']:.0f}", both["cell_keyframe_bytes"], f"{both['cell_encode_ms']:.2f}",
                   f"{both['cell_decode_ms']:.2f} (+ smoothing)"]])
    print(f"cells: {both['atlas_over_cell']:.1f}x fewer bytes than the atlas codec; {both['flips']:.0f} flips per tick, "
          f"independent-flip entropy {both['entropy_bytes']:.0f} B, cell frame = {both['cell_over_entropy']:.2f}x of it")
    service = []
    for kind, counts in (("atlas", args.viewers), ("cells", args.cell_viewers)):
        service += [asyncio.run(_measure_viewers(scene, int(n), args.seconds, kind)) for n in counts.split(",")]
    print(f"\nservice at {scene.tick_hz:g} Hz, viewers in a separate process, {args.seconds:g} s each:")
    _print_table(["codec", "viewers", "ticks", "server CPU ms/tick", "encode ms/tick", "encodes/tick", "sent B/tick", "skipped"],
                 [[r["codec"], r["viewers"], r["ticks"], f"{r['server_cpu_ms_per_tick']:.2f}", f"{r['encode_ms_per_tick']:.3f}",
                   f"{r['encodes_per_tick']:.2f}", f"{r['bytes_sent_per_tick']:.0f}", r["skipped"]] for r in service])
    return {"scene": scene.source, "codec": codec, "codecs": both, "service": service}
