"""``flatcloud bench sim``: what one tick costs, per stage, on OpenCL and in NumPy.

For each grid size (the default scene, or SCENE, scaled to n³ or to NXxNYxNZ) it warms the simulation up
until clouds exist, then measures in one run, side by side:

* the wall time of a full tick (automaton + smoothing + atlas, synchronised)
  on OpenCL, and its per-stage device time from profiling events;
* the same tick in the NumPy reference, from the same state;
* the tick with each effect switched off in turn (what that effect costs),
  alternated with the full tick from the same state;
* the tick with each smoothing kernel variant (``--smoothing-variants``, see
  :data:`flatcloud.server.sim.smoothing.SMOOTHING_VARIANTS`), from the same state,
  alternated a few ticks at a time so the machine's load falls on each alike;
* the same for the automaton's variants (``--automaton-variants``, see
  :data:`flatcloud.server.sim.automaton.AUTOMATON_VARIANTS`: one fused pass or a
  kernel per effect);
* the same for supply's threshold layouts (``--supply-variants``, see
  :data:`flatcloud.server.sim.automaton.SUPPLY_VARIANTS`: per-word profiles or
  full-grid per-cell tables);
* the same for the draws' two forms (``--draws-variants``, see
  :data:`flatcloud.server.sim.automaton.DRAWS_VARIANTS`: uint16 vectors or a
  cell at a time, the fallback where a compiler crashes on the vectors);
* the device's buffer-copy bandwidth, and two floors it puts under a tick:
  the bytes the tick's kernels must read and write once (:func:`tick_traffic`,
  a model of the pipeline's stages as built), and the fewest bytes any tick
  must move (:func:`minimal_traffic`: the automaton's planes in and out, the
  smoothing window's planes in, the atlas out), each divided by it.

Medians everywhere (the machine is shared and noisy).  Prints a table and
writes JSON.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Iterable

import numpy as np
import pyopencl as cl

from flatcloud.commands.args import grid_label
from flatcloud.core.files import atomic_write
from flatcloud.server.sim.automaton import (AUTOMATON_VARIANT_ENV, AUTOMATON_VARIANTS, DRAWS_VARIANT_ENV, DRAWS_VARIANTS,
                                        SUPPLY_VARIANT_ENV, SUPPLY_VARIANTS)
from flatcloud.server.sim.opencl import default_runtime
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.sim.scene import Effect, Scene, load_scene
from flatcloud.server.sim.twin import ReferenceSimulation
from flatcloud.server.sim.smoothing import SMOOTHING_VARIANT_ENV, SMOOTHING_VARIANTS


#: Stages whose device time is the automaton's, fused or not.
AUTOMATON_STAGES = ("automaton", "growth", "extinction", "supply", "wind")


def add_arguments(p) -> None:
    from flatcloud.commands import args as a
    from flatcloud.proto import limits

    p.add_argument("scene", nargs="?", help="scene to scale to each size (default: the built-in scene)")
    p.add_argument("--sizes", type=a.grid_sizes(2, limits.MAX_GRID_SIDE, limits.MAX_GRID_CELLS), default="64,128,256",
                   help="grids to measure, comma-separated: a cube side N or NXxNYxNZ, e.g. 256x256x32 (default 64,128,256)")
    p.add_argument("--ticks", type=a.integer(1, a.MAX_TICKS), default=30, help="measured OpenCL ticks per setting (default 30)")
    p.add_argument("--warmup", type=a.ticks, default=40, help="ticks run first so clouds exist (default 40)")
    p.add_argument("--reference-ticks", type=a.integer(1, a.MAX_TICKS), default=3, help="measured NumPy ticks per size (default 3)")
    p.add_argument("--spread", type=a.integer(1, limits.MAX_SMOOTHING_SPREAD), default=4, help="also measure the tick with smoothing spread over this many ticks (default 4; 1: skip)")
    p.add_argument("--smoothing-variants", type=_variant_list, default=list(SMOOTHING_VARIANTS),
                   help=f"smoothing kernel variants to compare, alternated in one run (default {','.join(SMOOTHING_VARIANTS)}; the first is the default)")
    p.add_argument("--automaton-variants", type=_automaton_variant_list, default=list(AUTOMATON_VARIANTS),
                   help=f"automaton variants to compare, alternated in one run (default {','.join(AUTOMATON_VARIANTS)}; the first is the default)")
    p.add_argument("--supply-variants", type=_supply_variant_list, default=list(SUPPLY_VARIANTS),
                   help=f"supply threshold layouts to compare, alternated in one run (default {','.join(SUPPLY_VARIANTS)}; the first is the default)")
    p.add_argument("--draws-variants", type=_draws_variant_list, default=list(DRAWS_VARIANTS),
                   help=f"forms of the supply and extinction draws to compare, alternated in one run (default {','.join(DRAWS_VARIANTS)})")
    p.add_argument("--rounds", type=a.integer(1, 100), default=5, help="alternations of the variants, --ticks split among them (default 5)")
    p.add_argument("--out", default="out/bench/sim.json", help="JSON output (default out/bench/sim.json)")
    p.set_defaults(run=run)


def _variant_list(text: str, known=SMOOTHING_VARIANTS) -> list[str]:
    """An argparse type: comma-separated smoothing variants, each known, none twice."""
    import argparse

    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if not names or unknown or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"expected distinct variants among {', '.join(known)}, got {text[:60]!r}")
    return names


def _automaton_variant_list(text: str) -> list[str]:
    """An argparse type: comma-separated automaton variants, each known, none twice."""
    return _variant_list(text, AUTOMATON_VARIANTS)


def _draws_variant_list(text: str) -> list[str]:
    """An argparse type: comma-separated draws forms, each known, none twice."""
    return _variant_list(text, DRAWS_VARIANTS)


def _supply_variant_list(text: str) -> list[str]:
    """An argparse type: comma-separated supply variants, each known, none twice."""
    return _variant_list(text, SUPPLY_VARIANTS)


def scaled(scene: Scene, size: tuple[int, int, int]) -> Scene:
    """The scene on another grid: ellipsoids keep their place and shape relative to the grid."""
    f = [n / o for n, o in zip(size, scene.size)]
    ellipsoids = tuple(
        replace(e, center=_xyz(min(c * s, n - 1) for c, s, n in zip(e.center, f, size)), radii=_xyz(r * s for r, s in zip(e.radii, f)))
        for e in scene.ellipsoids
    )
    nx, ny, nz = size
    return replace(scene, size=(nx, ny, nz), ellipsoids=ellipsoids)


def _xyz(values: Iterable[float]) -> tuple[float, float, float]:
    x, y, z = values
    return x, y, z


def copy_bandwidth(nbytes: int = 128 << 20, repeats: int = 7) -> float:
    """Device buffer-to-buffer copy bandwidth in bytes/s (read + write counted)."""
    rt = default_runtime()
    a, b = rt.buffer(nbytes), rt.buffer(nbytes)
    cl.enqueue_fill_buffer(rt.queue, a, np.array([1], np.uint8), 0, nbytes)   # a one-byte pattern
    times = []
    for _ in range(repeats):
        ev = cl.enqueue_copy(rt.queue, b, a)
        ev.wait()
        times.append((ev.profile.end - ev.profile.start) * 1e-9)
    return 2 * nbytes / statistics.median(times)


def tick_traffic(pipe: Pipeline, cloud_cells: int) -> dict[str, int]:
    """Bytes a full tick (step + atlas) of ``pipe`` must move, per built stage: each buffer
    its kernels read or write, counted once.  Dividing by copy bandwidth gives the floor."""
    sc, auto, sm = pipe.scene, pipe.automaton, pipe.smoothing
    P = auto.plane_bytes
    traffic = {}
    if auto.fused[False] is not None:   # one pass: the planes in and out once, the thresholds it reads
        traffic["automaton"] = int(6 * P + (4 * cloud_cells if auto.extinction is not None else 0) + sum(auto.supply_traffic))
    elif auto.growth is not None and auto.growth_active:
        traffic["growth"] = 6 * P                       # read hum, act, cld; write all three
    if auto.extinction is not None and auto.fused[False] is None:
        traffic["extinction"] = 2 * P + 4 * cloud_cells  # cld in place; thresholds where clouds are
    if auto.supplies and auto.fused[False] is None:   # per word of the box: the plane word in and out; the thresholds it reads
        traffic["supply"] = int(sum(8 * int(np.prod(words)) + thr
                                    for (_, _, _, _, (_, words)), thr in zip(auto.supplies, auto.supply_traffic)))
    if auto.wind is not None and auto.fused[False] is None:
        traffic["wind"] = 6 * P
    atlas_bytes = sc.layout.shape[0] * sc.layout.shape[1] * sc.layout.dtype.itemsize
    if sm.enabled:
        s = sc.cells * sm.sum_size
        passes = sc.smoothing.frames * P + 5 * s + s   # t, x, y and z passes
        if sm.spread > 1:   # a 1/spread share of the passes, z into integer sums, then the blend
            traffic["smoothing"] = 2 * P + (passes + sm.snap_size * sc.cells) // sm.spread
            traffic["atlas"] = 2 * sm.snap_size * sc.cells + atlas_bytes
        else:
            traffic["smoothing"] = 2 * P + passes - s
            traffic["atlas"] = s + atlas_bytes
    else:
        traffic["atlas"] = P + atlas_bytes
    return traffic


def minimal_traffic(pipe: Pipeline) -> dict[str, int]:
    """The fewest bytes any implementation of the tick must move: the automaton's planes in
    and out once, the smoothing window's cld planes in once, the atlas out once."""
    sc, auto, sm = pipe.scene, pipe.automaton, pipe.smoothing
    P = auto.plane_bytes
    atlas_bytes = sc.layout.shape[0] * sc.layout.shape[1] * sc.layout.dtype.itemsize
    automaton_built = any(x is not None for x in (auto.growth, auto.extinction, auto.supply, auto.wind))
    return {"automaton": 6 * P if automaton_built else 0,
            "smoothing": sc.smoothing.frames * P if sm.enabled else P,
            "atlas": atlas_bytes}


def _timed_ticks(sim, ticks: int) -> tuple[list[float], list[dict[str, float]]]:
    """Wall seconds of each full tick, and each tick's device seconds per stage."""
    walls, stages = [], []
    for _ in range(ticks):
        before = {k: s.device_s for k, s in getattr(sim, "stats", {}).items()}
        t0 = time.perf_counter()
        sim.step()
        if isinstance(sim, Pipeline):
            sim.enqueue_atlas()
            sim.sync()
        else:
            sim.atlas()
        walls.append(time.perf_counter() - t0)
        stages.append({k: s.device_s - before[k] for k, s in getattr(sim, "stats", {}).items()})
    return walls, stages


def _alternated_variants(scene: Scene, warm, args, env=SMOOTHING_VARIANT_ENV, names=None) -> dict[str, dict]:
    """Median tick and stage times of each variant (of the smoothing, or of what ``env`` selects) from
    ``warm``, the variants taking turns ``args.rounds`` times (the same ticks for each: the runs are deterministic)."""
    pipes = {}
    before = os.environ.get(env)
    try:
        for name in names if names is not None else args.smoothing_variants:
            os.environ[env] = name
            pipes[name] = Pipeline(scene, warm)
            _timed_ticks(pipes[name], 2)
    finally:
        if before is None:
            os.environ.pop(env, None)
        else:
            os.environ[env] = before
    return _alternate(pipes, args)


def _alternate(pipes: dict[str, Pipeline], args) -> dict[str, dict]:
    """Median tick and stage times of each pipeline, the pipelines taking turns ``args.rounds`` times (the load of
    the machine then weighs on each alike)."""
    walls: dict[str, list[float]] = {n: [] for n in pipes}
    stages: dict[str, list[dict[str, float]]] = {n: [] for n in pipes}
    chunk = max(1, -(-args.ticks // args.rounds))
    for _ in range(args.rounds):
        for name, p in pipes.items():
            w, st = _timed_ticks(p, chunk)
            walls[name] += w
            stages[name] += st
    return {name: {"tick_ms": statistics.median(walls[name]) * 1e3, "lanes": pipes[name].smoothing.lanes,
                   "automaton_device_ms": statistics.median(sum(t.get(k, 0.0) for k in AUTOMATON_STAGES) for t in stages[name]) * 1e3,
                   "stage_device_ms": {k: statistics.median(t[k] for t in stages[name]) * 1e3 for k in stages[name][0]}}
            for name in pipes}


def _effects_off(scene: Scene, warm, args) -> dict[str, dict]:
    """The tick with each effect switched off, alternated with the full tick from the same state: its median and what
    it saves against the full tick's median of the same rounds."""
    pipes = {"": Pipeline(scene, warm)}
    for effect in sorted(scene.effects, key=lambda e: e.value):
        pipes[effect.value] = Pipeline(scene.with_effects(scene.effects - {effect}), warm)
    for p in pipes.values():
        _timed_ticks(p, 2)
    timed = _alternate(pipes, args)
    full_ms = timed.pop("")["tick_ms"]
    return {name: {"tick_ms": t["tick_ms"], "saved_ms": full_ms - t["tick_ms"], "full_tick_ms": full_ms} for name, t in timed.items()}


def measure_size(scene: Scene, args, bandwidth: float) -> dict:
    pipe = Pipeline(scene)
    _timed_ticks(pipe, args.warmup)
    warm = pipe.state()
    walls, stages = _timed_ticks(pipe, args.ticks)
    stage_ms = {k: statistics.median(t[k] for t in stages) * 1e3 for k in stages[0] if any(t[k] for t in stages)}
    full_ms = statistics.median(walls) * 1e3

    ref = ReferenceSimulation(scene, warm)
    ref_walls, _ = _timed_ticks(ref, args.reference_ticks)
    ref_ms = statistics.median(ref_walls) * 1e3

    effects_off = _effects_off(scene, warm, args)

    variants = _alternated_variants(scene, warm, args) if scene.wants(Effect.SMOOTHING) else {}
    automaton_variants = _alternated_variants(scene, warm, args, AUTOMATON_VARIANT_ENV, args.automaton_variants)
    supply_variants = _alternated_variants(scene, warm, args, SUPPLY_VARIANT_ENV, args.supply_variants) if scene.wants(Effect.SUPPLY) else {}
    draws = scene.wants(Effect.SUPPLY) or scene.wants(Effect.EXTINCTION)
    draws_variants = _alternated_variants(scene, warm, args, DRAWS_VARIANT_ENV, args.draws_variants) if draws else {}

    spread = None
    if args.spread > 1 and scene.wants(Effect.SMOOTHING):
        sm = replace(scene.smoothing, spread=args.spread)
        spread_pipe = Pipeline(replace(scene, smoothing=sm), warm)
        _timed_ticks(spread_pipe, 2 * args.spread)
        spread_walls, spread_stages = _timed_ticks(spread_pipe, max(args.ticks, 2 * args.spread))
        spread = {"spread": args.spread, "tick_ms": statistics.median(spread_walls) * 1e3,
                  "smoothing_plus_atlas_device_ms": statistics.median(t["smoothing"] + t["atlas"] for t in spread_stages) * 1e3,
                  "lag_ticks": [args.spread - 1, 2 * args.spread - 2]}

    traffic = tick_traffic(pipe, cloud_cells=int(warm.cld.sum()))
    floor_ms = sum(traffic.values()) / bandwidth * 1e3
    minimal = minimal_traffic(pipe)
    minimal_ms = sum(minimal.values()) / bandwidth * 1e3
    for v in (*variants.values(), *automaton_variants.values(), *supply_variants.values(), *draws_variants.values()):
        v.update(times_floor=v["tick_ms"] / floor_ms, times_minimal_floor=v["tick_ms"] / minimal_ms)
    return {
        "size": list(scene.size), "cells": scene.cells, "cloud_cells": int(warm.cld.sum()),
        "opencl_tick_ms": full_ms, "opencl_tick_ms_all": [w * 1e3 for w in walls],
        "stage_device_ms": stage_ms, "numpy_tick_ms": ref_ms, "speedup": ref_ms / full_ms,
        "effects_off": effects_off, "smoothing_variants": variants, "automaton_variants": automaton_variants, "supply_variants": supply_variants, "draws_variants": draws_variants, "spread": spread, "traffic_bytes": traffic, "bandwidth_floor_ms": floor_ms,
        "times_floor": full_ms / floor_ms,
        "minimal_bytes": minimal, "minimal_floor_ms": minimal_ms, "times_minimal_floor": full_ms / minimal_ms,
    }


def run(args) -> int:
    base = load_scene(args.scene)
    rt = default_runtime()
    bandwidth = copy_bandwidth()
    print(f"device: {rt.device_name}; copy bandwidth {bandwidth / 1e9:.1f} GB/s (read+write)")
    results = []
    for size in args.sizes:
        scene = scaled(base, size)
        print(f"measuring {grid_label(size)} ...", flush=True)
        results.append(measure_size(scene, args, bandwidth))

    stage_names = sorted({k for r in results for k in r["stage_device_ms"]}, key=[*AUTOMATON_STAGES, "smoothing", "atlas"].index)
    header = ["size", "OpenCL ms", "NumPy ms", "speedup", "floor ms", "x floor", "min floor ms", "x min floor", *[f"{s} ms" for s in stage_names]]
    rows = [[grid_label(r['size']), f"{r['opencl_tick_ms']:.2f}", f"{r['numpy_tick_ms']:.1f}", f"{r['speedup']:.0f}x",
             f"{r['bandwidth_floor_ms']:.2f}", f"{r['times_floor']:.1f}", f"{r['minimal_floor_ms']:.2f}", f"{r['times_minimal_floor']:.1f}",
             *[f"{r['stage_device_ms'].get(s, 0):.3f}" for s in stage_names]]
            for r in results]
    _print_table(header, rows)
    print(f"\nmedian tick (ms) with one effect switched off, and what that saves against the full tick, alternated {args.rounds} times:")
    effects = sorted(results[0]["effects_off"])
    _print_table(["size", "all", *[f"no {e}" for e in effects]],
                 [[grid_label(r['size']), f"{next(iter(r['effects_off'].values()))['full_tick_ms']:.2f}" if r["effects_off"] else "-",
                   *[f"{r['effects_off'][e]['tick_ms']:.2f} (saves {r['effects_off'][e]['saved_ms']:+.2f})" for e in effects]] for r in results])

    if any(r["smoothing_variants"] for r in results):
        print(f"\nsmoothing kernel variants, alternated {args.rounds} times from the same state (FLATCLOUD_SMOOTHING):")
        _print_table(["size", "variant", "tick ms", "x floor", "x min floor", "smoothing ms", "atlas ms"],
                     [[grid_label(r['size']), name, f"{v['tick_ms']:.2f}", f"{v['times_floor']:.1f}", f"{v['times_minimal_floor']:.1f}",
                       f"{v['stage_device_ms'].get('smoothing', 0):.3f}", f"{v['stage_device_ms'].get('atlas', 0):.3f}"]
                      for r in results for name, v in r["smoothing_variants"].items()])

    _automaton_table(results, "automaton_variants", f"automaton variants, alternated {args.rounds} times from the same state "
                     "(FLATCLOUD_AUTOMATON; floors of the default)")
    if any(r["supply_variants"] for r in results):
        _automaton_table(results, "supply_variants", f"supply threshold layouts, alternated {args.rounds} times from the same "
                         "state (FLATCLOUD_SUPPLY; floors of the default)")

    if any(r["draws_variants"] for r in results):
        _automaton_table(results, "draws_variants", f"supply and extinction draws, alternated {args.rounds} times from the same "
                         "state (FLATCLOUD_DRAWS; floors of the default)")

    if any(r["spread"] for r in results):
        print(f"\nsmoothing spread over {args.spread} ticks (density lags {args.spread - 1}..{2 * args.spread - 2} ticks more):")
        _print_table(["size", "tick ms", "spread tick ms", "smoothing+atlas ms", "spread smoothing+atlas ms"],
                     [[grid_label(r['size']), f"{r['opencl_tick_ms']:.2f}", f"{r['spread']['tick_ms']:.2f}",
                       f"{r['stage_device_ms'].get('smoothing', 0) + r['stage_device_ms'].get('atlas', 0):.3f}",
                       f"{r['spread']['smoothing_plus_atlas_device_ms']:.3f}"] for r in results if r["spread"]])

    report = {"benchmark": "sim", "device": rt.device_name, "host": platform.node(), "python": platform.python_version(),
              "copy_bandwidth_gbs": bandwidth / 1e9, "ticks": args.ticks, "warmup": args.warmup, "results": results}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0



def _automaton_table(results: list[dict], key: str, title: str) -> None:
    """One table of the automaton's variants or supply layouts (``results[i][key]``): the tick and the automaton's stages."""
    print(f"\n{title}:")
    _print_table(["size", "variant", "tick ms", "x floor", "x min floor", "automaton total ms", *[f"{s} ms" for s in AUTOMATON_STAGES]],
                 [[grid_label(r['size']), name, f"{v['tick_ms']:.2f}", f"{v['times_floor']:.1f}", f"{v['times_minimal_floor']:.1f}",
                   f"{v['automaton_device_ms']:.3f}", *[f"{v['stage_device_ms'].get(s, 0):.3f}" for s in AUTOMATON_STAGES]]
                  for r in results for name, v in r[key].items()])

def _print_table(header, rows) -> None:
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows)]
    for line in (header, ["-" * w for w in widths], *rows):
        print("  ".join(str(c).rjust(w) for c, w in zip(line, widths)))
