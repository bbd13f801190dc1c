"""``flatcloud bench render``: ms per frame of the light pass and of the view pass, separately,
for Algorithm 1 (``forward``) and for the ``ms`` light model beside it.

Volumes are the default scene scaled to n³ and simulated for a while (so the
clouds have shape); each pass is timed with the GL pipeline drained
(``ctx.finish``) around it, median of several runs, on the context's device.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from flatcloud.bench.sim import _print_table, scaled
from flatcloud.files import atomic_write


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--sizes", type=a.integers(2, 4096), default="64,128", help="volume sides, slices = side (default 64,128)")
    p.add_argument("--resolutions", type=a.integers(1, 16384), default="256,512", help="square image sides (default 256,512)")
    p.add_argument("--repeats", type=a.integer(1, 1000), default=5, help="timed runs per setting (default 5)")
    p.add_argument("--ticks", type=a.ticks, default=40, help="simulation ticks before rendering (default 40)")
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
    from flatcloud.client.camera import Camera
    from flatcloud.client.lighting import LightSettings
    from flatcloud.client.renderer import Renderer, create_headless_context
    from flatcloud.server.pipeline import Pipeline
    from flatcloud.server.scene import default_scene

    ctx = create_headless_context()
    device = f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"
    print(f"GL device: {device}")
    settings = LightSettings(direction=(0.4, 0.3, 0.87), extinction=4.0, radius=1)
    ms = LightSettings(direction=settings.direction, extinction=4.0, radius=1, mode="ms", sky=(0.35, 0.55, 0.85))
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        scene = scaled(default_scene(), (n, n, n))
        pipe = Pipeline(scene)
        pipe.step(args.ticks)
        renderer = Renderer(scene.layout, ctx)
        renderer.upload_atlas(pipe.atlas())
        camera = Camera.orbit((n / 2, n / 2, n / 2), 1.6 * n * 3**0.5, -60, 20)
        for st in (settings, ms):
            _, light_ms = timed_gl(ctx, lambda: renderer.light_pass(st), args.repeats)
            for res in (int(s) for s in args.resolutions.split(",")):
                _, view_ms = timed_gl(ctx, lambda: renderer.view_pass(camera, (res, res), n, st), args.repeats)
                rows.append({"size": n, "slices": n, "resolution": res, "mode": st.mode, "light_pass_ms": light_ms,
                             "view_pass_ms": view_ms, "frame_ms": light_ms + view_ms})
    _print_table(["volume", "slices", "image", "mode", "light pass ms", "view pass ms", "frame ms"],
                 [[f"{r['size']}³", r["slices"], f"{r['resolution']}²", r["mode"], f"{r['light_pass_ms']:.1f}", f"{r['view_pass_ms']:.1f}",
                   f"{r['frame_ms']:.1f}"] for r in rows])
    report = {"benchmark": "render", "device": device, "repeats": args.repeats, "results": rows}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    return 0
