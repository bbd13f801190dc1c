"""``flatcloud bench render``: ms per frame of the light pass and of the view pass, separately,
for Algorithm 1 (``forward``) and for the ``ms`` light model beside it.

Volumes are the default scene scaled to n³ and simulated for a while (so the
clouds have shape), a dense n³ volume (every voxel > 0: nothing to skip), and
any ``--scene`` at its own size; each pass is timed with the GL pipeline drained
(``ctx.finish``) around it, median of several runs, on the context's device,
without and with skipping what is empty (``LightSettings.skip_empty``), alternating
in the same run.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any

from flatcloud.bench.sim import _print_table, scaled
from flatcloud.files import atomic_write


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--sizes", type=a.integers(2, 4096), default="64,128", help="volume sides, slices = side (default 64,128)")
    p.add_argument("--resolutions", type=a.integers(1, 16384), default="256,512", help="square image sides (default 256,512)")
    p.add_argument("--repeats", type=a.integer(1, 1000), default=5, help="timed runs per setting (default 5)")
    p.add_argument("--ticks", type=a.ticks, default=40, help="simulation ticks before rendering (default 40)")
    p.add_argument("--scene", action="append", default=[], help="also a scene file at its own size (repeatable)")
    p.add_argument("--scene-slices", type=a.integer(1, 4096), default=64, help="view slices for a --scene (default 64)")
    p.add_argument("--no-dense", action="store_true", help="leave out the dense volume")
    p.add_argument("--out", default="out/bench/render.json", help="JSON output (default out/bench/render.json)")
    p.set_defaults(run=run)


def timed_gl(ctx, fn, repeats: int):
    """(fn's result, median ms of ``repeats`` runs after one warm-up), the GL pipeline drained around each."""
    result = fn()
    ctx.finish()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ctx.finish()
        times.append(time.perf_counter() - t0)
    return result, statistics.median(times) * 1e3


def run(args) -> int:
    from dataclasses import replace

    import numpy as np

    from flatcloud.client.camera import Camera
    from flatcloud.client.lighting import LightSettings
    from flatcloud.client.renderer import Renderer, create_headless_context
    from flatcloud.server.pipeline import Pipeline
    from flatcloud.server.scene import default_scene, load_scene

    ctx = create_headless_context()
    device = f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"
    print(f"GL device: {device}")
    settings = LightSettings(direction=(0.4, 0.3, 0.87), extinction=4.0, radius=1)
    ms = LightSettings(direction=settings.direction, extinction=4.0, radius=1, mode="ms", sky=(0.35, 0.55, 0.85))
    def simulated(scene):
        pipe = Pipeline(scene)
        pipe.step(args.ticks)
        return scene.layout, pipe.atlas()

    volumes = []            # (name, layout, atlas, slices)
    for n in (int(s) for s in args.sizes.split(",")):
        layout, atlas = simulated(scaled(default_scene(), (n, n, n)))
        volumes.append((f"built-in {n}³", layout, atlas, n))
        if not args.no_dense:
            rng = np.random.default_rng(0)
            dense = rng.integers(1, layout.max_value + 1, (n, n, n)).astype(atlas.dtype)
            volumes.append((f"dense {n}³", layout, layout.pack(dense), n))
    for path in args.scene:
        scene = load_scene(path)
        layout, atlas = simulated(scene)
        nx, ny, nz = scene.size
        volumes.append((f"{Path(path).stem} {nx}x{ny}x{nz}", layout, atlas, args.scene_slices))
    rows = []
    for name, layout, atlas, slices in volumes:
        renderer = Renderer(layout, ctx)
        renderer.upload_atlas(atlas)
        occupied = float((renderer.occupancy > 0).mean())
        size = (layout.nx, layout.ny, layout.nz)
        centre = tuple(x / 2 for x in size)
        camera = Camera.orbit(centre, 1.6 * sum(x * x for x in size) ** 0.5, -60, 20)
        for base in (settings, ms):
            for res in (int(s) for s in args.resolutions.split(",")):
                row: dict[str, Any] = {"volume": name, "slices": slices, "resolution": res, "mode": base.mode, "occupied_bricks": occupied}
                # without and with skipping, alternating run by run (a shared machine's load drifts)
                times: dict[str, list[float]] = {}
                for _ in range(args.repeats):
                    for key, st in (("full", replace(base, skip_empty=False)), ("skip", base)):
                        _, light_ms = timed_gl(ctx, lambda: renderer.light_pass(st), 1)
                        _, view_ms = timed_gl(ctx, lambda: renderer.view_pass(camera, (res, res), slices, st), 1)
                        times.setdefault(f"{key}_light_pass_ms", []).append(light_ms)
                        times.setdefault(f"{key}_view_pass_ms", []).append(view_ms)
                for key in ("full", "skip"):
                    light_ms, view_ms = (statistics.median(times[f"{key}_{p}_pass_ms"]) for p in ("light", "view"))
                    row.update({f"{key}_light_pass_ms": light_ms, f"{key}_view_pass_ms": view_ms, f"{key}_frame_ms": light_ms + view_ms})
                rows.append(row)
    _print_table(["volume", "occupied", "slices", "image", "mode", "light ms", "view ms", "frame ms",
                  "light ms skip", "view ms skip", "frame ms skip", "speed-up"],
                 [[r["volume"], f"{100 * r['occupied_bricks']:.0f}%", r["slices"], f"{r['resolution']}²", r["mode"],
                   f"{r['full_light_pass_ms']:.1f}", f"{r['full_view_pass_ms']:.1f}", f"{r['full_frame_ms']:.1f}",
                   f"{r['skip_light_pass_ms']:.1f}", f"{r['skip_view_pass_ms']:.1f}", f"{r['skip_frame_ms']:.1f}",
                   f"{r['full_frame_ms'] / r['skip_frame_ms']:.2f}x"] for r in rows])
    report = {"benchmark": "render", "device": device, "repeats": args.repeats, "results": rows}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0
