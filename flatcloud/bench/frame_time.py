"""``flatcloud bench render``: ms per frame of the light pass and of the view pass, separately,
for Algorithm 1 (``forward``) and for the ``ms`` light model beside it.

Volumes are the default scene scaled to n³ and simulated for a while (so the
clouds have shape), a dense n³ volume (every voxel > 0: nothing to skip), and
any ``--scene`` at its own size; with ``--occupancy``, also n³ volumes with that share of their bricks
occupied, in clustered blobs (where skipping stops paying: the renderer's rule); each pass is timed with the GL pipeline drained
(``ctx.finish``) around it, median of several runs, on the context's device,
without and with skipping what is empty (``LightSettings.skip_empty``), alternating
in the same run; with ``--forced`` also skipping on every pass (the renderer's rule off, as before it
had one).
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any

from flatcloud.bench.sim import _print_table, scaled
from flatcloud.core.files import atomic_write


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--sizes", type=a.integers(2, 4096), default="64,128", help="volume sides, slices = side (default 64,128)")
    p.add_argument("--resolutions", type=a.integers(1, 16384), default="256,512", help="square image sides (default 256,512)")
    p.add_argument("--repeats", type=a.integer(1, 1000), default=5, help="timed runs per setting (default 5)")
    p.add_argument("--ticks", type=a.ticks, default=40, help="simulation ticks before rendering (default 40)")
    p.add_argument("--scene", action="append", default=[], help="also a scene file at its own size (repeatable)")
    p.add_argument("--scene-slices", type=a.integer(1, 4096), default=64, help="view slices for a --scene (default 64)")
    p.add_argument("--no-dense", action="store_true", help="leave out the dense volume")
    p.add_argument("--occupancy", type=a.integers(1, 100), default=None,
                   help="also n³ volumes with these percentages of their bricks occupied, clustered (e.g. 10,25,50,75,100)")
    p.add_argument("--forced", action="store_true", help="also time skipping forced on every pass (the renderer's rule off)")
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


def clustered(layout, share: float, rng):
    """An atlas of ``layout`` whose bricks (client/renderer.py BRICK) are occupied in the ``share`` of
    them where smoothed noise is highest (blobs, as clouds are), every voxel of those > 0, the rest 0."""
    import numpy as np

    from flatcloud.client.skip import BRICK

    nx, ny, nz = layout.nx, layout.ny, layout.nz
    field = rng.random((nz, -(-ny // BRICK), -(-nx // BRICK)))
    for _ in range(3):          # a box blur, 5 bricks wide, three times: blobs a few bricks across
        for axis in range(3):
            field = sum(np.roll(field, d, axis=axis) for d in range(-2, 3))
    occupied = np.zeros(field.size, bool)
    occupied[np.argsort(field, axis=None, kind="stable")[field.size - round(share * field.size):]] = True
    voxels = np.repeat(np.repeat(occupied.reshape(field.shape), BRICK, axis=1), BRICK, axis=2)[:, :ny, :nx]
    values = rng.integers(1, layout.max_value + 1, (nz, ny, nx))
    return layout.pack(np.where(voxels, values, 0).astype(layout.dtype))


def run(args) -> int:
    from dataclasses import replace

    import numpy as np

    from flatcloud.client.camera import Camera
    from flatcloud.client.lighting import LightSettings
    from flatcloud.client.gl_support import create_headless_context
    from flatcloud.client.renderer import Renderer
    from flatcloud.client.skip import SkipRule
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import default_scene, load_scene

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
        for pct in (int(s) for s in args.occupancy.split(",")) if args.occupancy else ():
            volumes.append((f"clustered {n}³ {pct}%", layout, clustered(layout, pct / 100, np.random.default_rng(pct)), n))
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
        reaching = float(renderer.reach_share())
        size = (layout.nx, layout.ny, layout.nz)
        centre = tuple(x / 2 for x in size)
        camera = Camera.orbit(centre, 1.6 * sum(x * x for x in size) ** 0.5, -60, 20)
        for base in (settings, ms):
            for res in (int(s) for s in args.resolutions.split(",")):
                row: dict[str, Any] = {"volume": name, "slices": slices, "resolution": res, "mode": base.mode, "occupied_bricks": occupied,
                                       "reaching_bricks": reaching}
                # without and with skipping, alternating run by run (a shared machine's load drifts)
                times: dict[str, list[float]] = {}
                runs: list[tuple[str, LightSettings, SkipRule | None]] = [("full", replace(base, skip_empty=False), None),
                                                                           ("skip", base, None)]
                if args.forced:
                    runs.append(("forced", base, SkipRule(always=True)))
                for _ in range(args.repeats):
                    for key, st, rule in runs:
                        renderer.skip_rule = rule or SkipRule()
                        _, light_ms = timed_gl(ctx, lambda: renderer.light_pass(st), 1)
                        _, view_ms = timed_gl(ctx, lambda: renderer.view_pass(camera, (res, res), slices, st), 1)
                        times.setdefault(f"{key}_light_pass_ms", []).append(light_ms)
                        times.setdefault(f"{key}_view_pass_ms", []).append(view_ms)
                renderer.skip_rule = SkipRule()
                renderer.light_pass(base)
                renderer.view_pass(camera, (res, res), slices, base)
                row["paths"] = [renderer.stats.light_path, renderer.stats.view_path]      # the rule's, light and view
                for key, _, _ in runs:
                    light_ms, view_ms = (statistics.median(times[f"{key}_{p}_pass_ms"]) for p in ("light", "view"))
                    row.update({f"{key}_light_pass_ms": light_ms, f"{key}_view_pass_ms": view_ms, f"{key}_frame_ms": light_ms + view_ms})
                rows.append(row)
    forced = ["light ms forced", "view ms forced", "frame ms forced"] if args.forced else []
    _print_table(["volume", "occupied", "reaching", "slices", "image", "mode", "light ms", "view ms", "frame ms",
                  "light ms skip", "view ms skip", "frame ms skip", "speed-up", "paths", *forced],
                 [[r["volume"], f"{100 * r['occupied_bricks']:.0f}%", f"{100 * r['reaching_bricks']:.0f}%", r["slices"],
                   f"{r['resolution']}²", r["mode"],
                   f"{r['full_light_pass_ms']:.1f}", f"{r['full_view_pass_ms']:.1f}", f"{r['full_frame_ms']:.1f}",
                   f"{r['skip_light_pass_ms']:.1f}", f"{r['skip_view_pass_ms']:.1f}", f"{r['skip_frame_ms']:.1f}",
                   f"{r['full_frame_ms'] / r['skip_frame_ms']:.2f}x", "/".join(r["paths"]),
                   *([f"{r['forced_light_pass_ms']:.1f}", f"{r['forced_view_pass_ms']:.1f}", f"{r['forced_frame_ms']:.1f}"]
                     if args.forced else [])] for r in rows])
    report = {"benchmark": "render", "device": device, "repeats": args.repeats, "results": rows}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0
