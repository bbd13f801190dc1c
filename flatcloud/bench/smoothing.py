"""``flatcloud bench smoothing``: a viewer's exact NumPy smoothing per tick (``proto/smoothing.py``).

A cell-codec viewer (``watch``, ``CellReplica``) rebuilds the atlas from the
cloud cells with the very NumPy code the server's kernels are tested against.
For each scene (default: the built-in one and ``server/scenes/sky.toml``, each
with its own smoothing window) the OpenCL pipeline runs from tick 0 and a
``SmoothingHistory`` takes its cld plane every tick, packed as a viewer holds
it; the last ``--ticks`` of ``--warmup + --ticks`` are timed, medians of: the
whole tick (``push`` + ``atlas``, what a viewer pays), and its parts, the
integer sums, the quantisation and placing the texels in the atlas's tiles.  Every atlas is compared with the
pipeline's: the table says whether all were exact.  Prints a table and
writes JSON.
"""

from __future__ import annotations

import json
import statistics
import time
from importlib import resources
from pathlib import Path

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("scenes", nargs="*", help="scene files (default: the built-in scene and server/scenes/sky.toml)")
    p.add_argument("--warmup", type=a.ticks, default=20, help="simulated ticks before timing (default 20)")
    p.add_argument("--ticks", type=a.integer(1, 10000), default=15, help="ticks timed per scene (default 15)")
    p.add_argument("--out", default="out/bench/smoothing.json", help="JSON output (default out/bench/smoothing.json)")
    p.set_defaults(run=run)


def _median_ms(times: list[float]) -> float:
    return statistics.median(times) * 1e3


def run(args) -> int:
    import numpy as np

    from flatcloud.core.errors import Failure
    from flatcloud.proto import bitplanes
    from flatcloud.proto.smoothing import SmoothingHistory, quantise
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import Effect, default_scene, load_scene

    if args.scenes:
        scenes = [load_scene(path) for path in args.scenes]
    else:
        with resources.as_file(resources.files("flatcloud.server").joinpath("scenes/sky.toml")) as sky:
            scenes = [default_scene(), load_scene(sky)]
    results: list[dict] = []
    for scene in scenes:
        smoothing = scene.smoothing if scene.wants(Effect.SMOOTHING) else None
        layout = scene.layout
        pipe = Pipeline(scene)
        history = SmoothingHistory(smoothing, bitplanes.pack(pipe.state().cld), pipe.tick, layout.nx)
        times: dict[str, list[float]] = {"tick": [], "sums": [], "quantise": [], "place": []}
        exact = True
        for t in range(args.warmup + args.ticks):
            pipe.step()
            cld = pipe.state().cld
            words = bitplanes.pack(cld)             # as a cell delta leaves it: not a viewer's cost here
            t0 = time.perf_counter()
            history.push(words, pipe.tick)
            atlas = history.atlas(layout)
            t1 = time.perf_counter()
            if t >= args.warmup:
                times["tick"].append(t1 - t0)
                # the parts, once more on the same history (the tick above is what a viewer runs)
                t2 = time.perf_counter()
                sums, total = history.sums(narrow=True)
                t3 = time.perf_counter()
                q = quantise(sums, total, layout)
                t4 = time.perf_counter()
                layout.place(np.zeros(layout.shape, layout.dtype), 0, q)
                t5 = time.perf_counter()
                times["sums"].append(t3 - t2)
                times["quantise"].append(t4 - t3)
                times["place"].append(t5 - t4)
                exact = exact and bool(np.array_equal(atlas, pipe.atlas()))
        sm = smoothing
        results.append({
            "scene": scene.source, "size": list(scene.size), "cells": scene.cells,
            "window": None if sm is None else {"radius": sm.radius, "frames": sm.frames, "kernel": sm.kernel.value, "spread": sm.spread},
            "atlas_bits": layout.bits, "exact": exact, "cloud_cells": int(cld.sum()),
            **{f"{k}_ms": _median_ms(v) for k, v in times.items()},
        })
    _print_table(["scene", "grid", "window", "tick ms", "sums ms", "quantise ms", "place ms", "exact"],
                 [[Path(r["scene"]).name, "x".join(map(str, r["size"])),
                   "none" if r["window"] is None else f"{r['window']['kernel']} r={r['window']['radius']} frames={r['window']['frames']}",
                   f"{r['tick_ms']:.2f}", f"{r['sums_ms']:.2f}", f"{r['quantise_ms']:.2f}", f"{r['place_ms']:.2f}",
                   "yes" if r["exact"] else "NO"] for r in results])
    report = {"benchmark": "smoothing", "warmup": args.warmup, "ticks": args.ticks, "results": results}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    if not all(r["exact"] for r in results):
        raise Failure("the NumPy smoothing's atlas differed from the server's: see the table")
    return 0
