"""Cell payloads against the atlas codec, per tick, on the server's own states.

For a scene file and the built-in scene: runs the OpenCL pipeline past a
warm-up, then per tick measures

* the atlas codec's delta (proto/delta.py ``Compressor.delta`` payload, and the
  whole Delta frame ``server/encode/encoder.py`` would send),
* each cell-delta method's payload (proto/cells.py) and the adaptive choice,
* the number of flipped cells after the wind shift and the entropy of that
  many independent flips, log2 C(cells, flips) / 8 bytes,
* encode ms (server) and decode ms (viewer: wind shift plus changes) per method,

and once at the end the keyframes of both codecs.  Prints a table of medians
and writes JSON (per tick and medians).

    python -m flatcloud.bench.cell_payloads [scene.toml] --ticks 40 --warmup 60
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write
from flatcloud.proto import bitplanes, cells
from flatcloud.proto.cells import CellCompressor, Method
from flatcloud.proto.delta import Compressor
from flatcloud.server.encode.encoder import DeltaEncoder
from flatcloud.server.sim.scene import Effect, load_scene

SKY = Path(__file__).resolve().parents[2] / "server" / "scenes" / "sky.toml"
ADAPTIVE = (Method.XOR, Method.POSITIONS, Method.SPLIT)


def flip_entropy_bytes(cells_count: int, flips: int) -> float:
    """log2 C(cells, flips) / 8: the size of that many independent, uniformly placed flips."""
    return (math.lgamma(cells_count + 1) - math.lgamma(flips + 1) - math.lgamma(cells_count - flips + 1)) / math.log(2) / 8


def _ms(f, *args, repeat: int = 1):
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f(*args)
        best = min(best, time.perf_counter() - t0)
    return out, best * 1e3


def measure_scene(scene_path, ticks: int, warmup: int, level: int = 1) -> dict:
    from flatcloud.server.sim.pipeline import Pipeline   # OpenCL: imported only when measuring

    scene = load_scene(scene_path)
    nx, shape = scene.nx, scene.shape
    pipe = Pipeline(scene)
    pipe.step(warmup)
    atlas_codec, cell_codec = Compressor(level), CellCompressor(level)
    encoder = DeltaEncoder(scene.layout, level)

    plane = bitplanes.pack(pipe.state().cld)
    atlas = pipe.atlas()
    encoder.push(pipe.tick, atlas)
    window = [plane]                       # newest first, for the keyframe at the end
    steps: list[np.ndarray] = []
    rows = []
    for _ in range(ticks):
        tick = pipe.tick
        shifts = scene.wind_shifts(tick) if scene.wants(Effect.WIND) else np.zeros(scene.nz, np.int32)
        pipe.step()
        new_plane = bitplanes.pack(pipe.state().cld)
        new_atlas = pipe.atlas()

        (_, atlas_payload), atlas_enc_ms = _ms(atlas_codec.delta, atlas, new_atlas, scene.layout)
        frame = encoder.push(pipe.tick, new_atlas)
        assert frame is not None, "the encoder holds the previous tick, so every push after the first is a delta"

        shifted, shift_ms = _ms(cells.shift_plane, plane, shifts, nx)
        flips = int(np.unpackbits((shifted ^ new_plane).view(np.uint8)).sum())
        row = {"tick": pipe.tick, "flips": flips, "raw_flips": int(np.unpackbits((plane ^ new_plane).view(np.uint8)).sum()),
               "entropy_bytes": flip_entropy_bytes(scene.cells, flips),
               "atlas_delta_bytes": len(atlas_payload), "atlas_frame_bytes": len(frame.data), "atlas_encode_ms": atlas_enc_ms,
               "wind_shift_ms": shift_ms}
        for method in Method:
            payloads, enc_ms = _ms(cell_codec.delta_payloads, shifted, new_plane, nx, (method,))
            payload = payloads[method]
            decoded, dec_ms = _ms(cells.decode_changes, payload, shape, shifted)
            if not np.array_equal(decoded, new_plane):
                raise AssertionError(f"{method.name} did not round-trip at tick {pipe.tick}")
            row[f"{method.name.lower()}_bytes"] = len(payload)
            row[f"{method.name.lower()}_encode_ms"] = enc_ms
            row[f"{method.name.lower()}_decode_ms"] = dec_ms
        best, enc_ms = _ms(cell_codec.delta, shifted, new_plane, nx, ADAPTIVE)
        _, dec_ms = _ms(cells.apply_delta, plane, shape, shifts, best)
        row.update(cell_bytes=len(best), cell_method=Method(best[0]).name, cell_encode_ms=enc_ms, cell_apply_ms=dec_ms)
        rows.append(row)

        window.insert(0, new_plane)
        steps.insert(0, shifts)
        plane, atlas = new_plane, new_atlas

    frames: int | None = scene.smoothing.frames if scene.wants(Effect.SMOOTHING) else 1
    if scene.wants(Effect.SMOOTHING) and scene.smoothing.spread > 1:
        frames = None   # the spread window needs the pipeline's job state (integration); not measured here
    keyframes = {"atlas_keyframe_bytes": len(atlas_codec.keyframe(atlas))}
    if frames is not None and len(window) >= frames:
        kf, kf_ms = _ms(cell_codec.keyframe, window[:frames], steps[:frames - 1], nx)
        keyframes.update(cell_keyframe_bytes=len(kf), cell_keyframe_encode_ms=kf_ms, cell_keyframe_planes=frames)

    numeric = [k for k, v in rows[0].items() if isinstance(v, (int, float)) and k != "tick"]
    medians = {k: statistics.median(r[k] for r in rows) for k in numeric}
    methods_used = {m.name: sum(r["cell_method"] == m.name for r in rows) for m in ADAPTIVE}
    return {"scene": scene.source, "grid": list(scene.size), "cells": scene.cells, "warmup": warmup, "ticks": ticks,
            "zstd_level": level, "medians": medians, "adaptive_choices": methods_used, **keyframes, "per_tick": rows}


def _table(results: list[dict]) -> None:
    header = ["scene", "flips", "entropy B", "atlas delta B", "xor B", "positions B", "runs B", "split B", "cell B",
              "atlas/cell", "cell/entropy", "cell enc ms", "cell apply ms", "atlas enc ms"]
    rows = []
    for r in results:
        m = r["medians"]
        rows.append([Path(r["scene"]).name, f"{m['flips']:.0f}", f"{m['entropy_bytes']:.0f}", f"{m['atlas_delta_bytes']:.0f}",
                     f"{m['xor_bytes']:.0f}", f"{m['positions_bytes']:.0f}", f"{m['runs_bytes']:.0f}", f"{m['split_bytes']:.0f}",
                     f"{m['cell_bytes']:.0f}", f"{m['atlas_delta_bytes'] / m['cell_bytes']:.1f}",
                     f"{m['cell_bytes'] / m['entropy_bytes']:.2f}", f"{m['cell_encode_ms']:.1f}", f"{m['cell_apply_ms']:.1f}",
                     f"{m['atlas_encode_ms']:.1f}"])
    _print_table(header, rows)
    print()
    _print_table(["scene", "atlas keyframe B", "cell keyframe B", "adaptive choices"],
                 [[Path(r["scene"]).name, r["atlas_keyframe_bytes"], r.get("cell_keyframe_bytes", "-"),
                   ", ".join(f"{k} {v}" for k, v in r["adaptive_choices"].items() if v)] for r in results])


def run(scene_path=None, ticks: int = 40, warmup: int = 60, out: str | Path = "out/bench/cell_payloads.json",
        level: int = 1) -> list[dict]:
    """Measure ``scene_path`` (default: server/scenes/sky.toml) and the built-in scene; print medians, write JSON."""
    if ticks < 1 or warmup < 0:
        raise ValueError(f"need ticks >= 1 and warmup >= 0, got {ticks} and {warmup}")
    results = [measure_scene(scene_path or SKY, ticks, warmup, level), measure_scene(None, ticks, warmup, level)]
    _table(results)
    atomic_write(out, lambda p: Path(p).write_text(json.dumps(results, indent=1)))
    print(f"\nwrote {out}")
    return results


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", help="scene file (default: server/scenes/sky.toml); the built-in scene is always measured too")
    p.add_argument("--ticks", type=int, default=40, help="ticks measured (default 40)")
    p.add_argument("--warmup", type=int, default=60, help="ticks before measuring (default 60)")
    p.add_argument("--level", type=int, default=1, help="zstd level of both codecs (default 1, the server's)")
    p.add_argument("--out", default="out/bench/cell_payloads.json", help="JSON output (default out/bench/cell_payloads.json)")
    a = p.parse_args(argv)
    run(a.scene, a.ticks, a.warmup, a.out, a.level)


if __name__ == "__main__":
    main()
