"""``flatcloud bench startup``: what the build guard costs a start, cold and warm.

Each run is a fresh process (``python -m flatcloud.bench.startup SCENE``) that
chooses the device, builds the scene's pipeline, runs one tick and makes the
atlas, timed from the first OpenCL call to the atlas:

* ``in-process, cold``: ``FLATCLOUD_BUILD_GUARD=0``, empty PoCL and verdict
  caches (what a start cost before the guard, on a new machine);
* ``guarded, cold``: the guard on, empty caches (the first start on a new
  machine: every program probed in a child, its binary adopted);
* ``guarded, warm``: the guard on, the caches the cold run left (every later
  start: one verdict file read a program).

The settings take turns ``--rounds`` times (the machine's load falls on each
alike); medians.  Prints a table and writes JSON.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write

SETTINGS = ("in-process, cold", "guarded, cold", "guarded, warm")


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("scenes", nargs="*", help="scene files (default: the built-in scene and server/scenes/sky.toml)")
    p.add_argument("--rounds", type=a.integer(1, 20), default=3, help="alternations of the settings (default 3)")
    p.add_argument("--out", default="out/bench/startup.json", help="JSON output (default out/bench/startup.json)")
    p.set_defaults(run=run)


def _one_start(scene: str | None, guard: bool, caches: Path) -> float:
    """Seconds from the first OpenCL call to the first atlas, in a fresh process with these caches."""
    env = dict(os.environ, POCL_CACHE_DIR=str(caches / "pocl"), FLATCLOUD_CACHE_DIR=str(caches / "flatcloud"),
               FLATCLOUD_BUILD_GUARD="1" if guard else "0")
    env.pop("FLATCLOUD_FAULT_BUILD", None)
    done = subprocess.run([sys.executable, "-m", "flatcloud.bench.startup", scene or ""], capture_output=True, text=True,
                          env=env, timeout=1800)
    if done.returncode != 0:
        from flatcloud.core.errors import Failure

        said = [ln for ln in done.stderr.splitlines() if ln.strip()]
        raise Failure(f"a timed start failed (exit {done.returncode}): {said[-1] if said else 'no output'}")
    return float(done.stdout.split()[-1])


def run(args) -> int:
    from importlib import resources

    scenes = list(args.scenes) or [None, str(resources.files("flatcloud.server").joinpath("scenes/sky.toml"))]
    results: list[dict[str, Any]] = []
    for scene in scenes:
        name = scene or "<built-in default scene>"
        print(f"measuring {name} ...", flush=True)
        times: dict[str, list[float]] = {s: [] for s in SETTINGS}
        for _ in range(args.rounds):
            with tempfile.TemporaryDirectory(prefix="flatcloud-bench-") as a, tempfile.TemporaryDirectory(prefix="flatcloud-bench-") as b:
                times["in-process, cold"].append(_one_start(scene, False, Path(a)))
                times["guarded, cold"].append(_one_start(scene, True, Path(b)))
                times["guarded, warm"].append(_one_start(scene, True, Path(b)))
        results.append({"scene": name, "seconds": times, "median_s": {s: statistics.median(t) for s, t in times.items()}})
    _print_table(["scene", *SETTINGS, "cold: guarded / in-process"],
                 [[r["scene"], *(f"{r['median_s'][s]:.2f} s" for s in SETTINGS),
                   f"{r['median_s']['guarded, cold'] / r['median_s']['in-process, cold']:.2f}x"] for r in results])
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps({"benchmark": "startup", "rounds": args.rounds,
                                                                          "results": results}, indent=2)))
    print(f"\nwrote {args.out}")
    return 0


def _timed_start(scene_path: str) -> float:
    from flatcloud.server.sim.opencl import Runtime
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import load_scene

    scene = load_scene(scene_path or None)
    start = time.perf_counter()
    pipe = Pipeline(scene, runtime=Runtime.create())
    pipe.step()
    pipe.atlas()
    pipe.sync()
    return time.perf_counter() - start


if __name__ == "__main__":
    print(f"{_timed_start(sys.argv[1] if len(sys.argv) > 1 else ''):.4f}")
