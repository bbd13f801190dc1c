"""``flatcloud bench gl-smoothing``: a cell-codec viewer's smoothing per tick, GL against NumPy, next to the light pass.

For each scene (default: the built-in one and ``server/scenes/sky.toml``) the
OpenCL pipeline runs from tick 0 and both viewer histories take its cld plane
every tick; the last ``--ticks`` of ``--warmup + --ticks`` are timed, medians of:

* NumPy: ``SmoothingHistory.push`` + ``atlas`` (what ``watch``/``StreamViewer`` run);
* GL: ``GLSmoothing.push`` + ``changed_tiles`` with the pipeline drained
  (``ctx.finish``): the atlas and the renderer's density texture are then current;
* GL + read-back: the same plus ``atlas()`` (what hashing the replica every frame costs);
* the light pass of the same volume (``Renderer.light_pass``, as ``bench render`` times it);
* a viewer's whole frame, decode + smoothing + hash: the tick's CellDelta (from a
  ``CellEncoder`` fed as the service feeds it) applied by the NumPy ``CellReplica``
  (``watch``) and by the ``GLCellReplica`` writing a renderer's density (``view``/``render``).

Every GL atlas is compared with the pipeline's: the table says whether all were exact.
"""

from __future__ import annotations

import json
import statistics
import time
from importlib import resources
from pathlib import Path

from flatcloud.bench.frame_time import timed_gl
from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("scenes", nargs="*", help="scene files (default: the built-in scene and server/scenes/sky.toml)")
    p.add_argument("--warmup", type=a.ticks, default=40, help="simulated ticks before recording (default 40)")
    p.add_argument("--ticks", type=a.integer(2, 10000), default=30, help="ticks timed per scene (default 30)")
    p.add_argument("--repeats", type=a.integer(1, 1000), default=5, help="timed light passes (default 5)")
    p.add_argument("--out", default="out/bench/gl_smoothing.json", help="JSON output (default out/bench/gl_smoothing.json)")
    p.set_defaults(run=run)


def _median_ms(times: list[float]) -> float:
    return statistics.median(times) * 1e3


def run(args) -> int:
    import numpy as np

    from flatcloud.client.gl_smoothing import GLSmoothing
    from flatcloud.client.lighting import LightSettings
    from flatcloud.client.gl_support import create_headless_context
    from flatcloud.client.renderer import Renderer
    from flatcloud.core.errors import Failure
    from flatcloud.proto import bitplanes
    from flatcloud.proto.smoothing import SmoothingHistory
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.client.cell_replica import CellReplica
    from flatcloud.client.gl_cell_replica import GLCellReplica, GLThread
    from flatcloud.proto import messages
    from flatcloud.proto.cell_stream import settings_of
    from flatcloud.proto.delta import atlas_hash
    from flatcloud.server.encode.cell_encoder import CellEncoder
    from flatcloud.server.sim.scene import Effect, default_scene, load_scene
    from flatcloud.server.serve.core import step_rule

    ctx = create_headless_context()
    device = f"{ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']})"
    print(f"GL device: {device}")
    settings = LightSettings(direction=(0.4, 0.3, 0.87), extinction=4.0, radius=1)
    if args.scenes:
        scenes = [load_scene(path) for path in args.scenes]
    else:
        with resources.as_file(resources.files("flatcloud.server").joinpath("scenes/sky.toml")) as sky:
            scenes = [default_scene(), load_scene(sky)]
    rows = []
    for scene in scenes:
        smoothing = scene.smoothing if scene.wants(Effect.SMOOTHING) else None
        layout = scene.layout
        pipe = Pipeline(scene)              # tick 0: both histories start from the same plane as the server's
        history = SmoothingHistory(smoothing, pipe.state().cld, pipe.tick)
        gls = GLSmoothing(ctx, layout, smoothing, bitplanes.pack(pipe.state().cld), pipe.tick)
        numpy_times, gl_times, readback_times, exact = [], [], [], True
        summary = messages.SceneSummary(layout, scene.tick_hz, tuple(sorted(e.value for e in scene.effects)), messages.Light(), scene.seed,
                                 scene.source, settings_of(scene.smoothing, scene.wind))
        encoder = CellEncoder(scene.shape, layout.shape[0] * layout.shape[1] * layout.dtype.itemsize)
        gl_replica = GLCellReplica(layout, summary, GLThread(ctx))
        replicas: dict[str, CellReplica] = {"numpy": CellReplica(layout, summary), "gl": gl_replica}
        replica_times: dict[str, list[float]] = {k: [] for k in replicas}

        def feed(atlas) -> None:
            shifts = scene.wind_shifts(pipe.tick - 1) if scene.wants(Effect.WIND) else np.zeros(scene.nz, np.int32)
            encoder.push(pipe.tick, bitplanes.pack(pipe.state().cld), shifts, step_rule(scene), 0, atlas_hash(atlas))
        feed(pipe.atlas())
        for n in range(args.warmup + args.ticks):
            pipe.step()
            plane, want = pipe.state().cld, pipe.atlas()
            words = bitplanes.pack(plane)
            timed = n >= args.warmup
            feed(want)
            for name, rep in replicas.items():
                enc = encoder.frame_for(rep.tick if rep.valid else None)
                frame = messages.decode(enc.data) if enc is not None else None
                if not isinstance(frame, (messages.CellKeyframe, messages.CellDelta)):
                    raise Failure(f"the cell encoder gave no cell frame for tick {pipe.tick}")
                ctx.finish()
                start = time.perf_counter()
                applied = rep.apply(frame)
                ctx.finish()
                replica_times[name] += [time.perf_counter() - start] if timed and isinstance(frame, messages.CellDelta) else []
                exact &= applied.hash_ok
            start = time.perf_counter()
            history.push(plane, pipe.tick)
            history.atlas(layout)
            numpy_times += [time.perf_counter() - start] if timed else []
            ctx.finish()
            start = time.perf_counter()
            gls.push(words, pipe.tick)
            gls.changed_tiles()
            ctx.finish()
            gl_times += [time.perf_counter() - start] if timed else []
            start = time.perf_counter()
            atlas = gls.atlas()
            readback_times += [time.perf_counter() - start] if timed else []
            exact &= bool(np.array_equal(atlas, want))
        renderer = Renderer(layout, ctx)
        renderer.upload_atlas(want)
        _, light_ms = timed_gl(ctx, lambda: renderer.light_pass(settings), args.repeats)
        gls.release()
        gl_replica.release()
        gl_ms = _median_ms(gl_times)
        rows.append({"scene": scene.source, "size": list(scene.size), "bits": layout.bits,
                     "smoothing": None if smoothing is None else
                     {"radius": smoothing.radius, "frames": smoothing.frames, "kernel": smoothing.kernel.value, "spread": smoothing.spread},
                     "plane_bytes": bitplanes.plane_bytes(scene.shape), "ticks": args.ticks,
                     "numpy_ms": _median_ms(numpy_times), "gl_ms": gl_ms,
                     "gl_readback_ms": gl_ms + _median_ms(readback_times), "light_pass_ms": light_ms,
                     "gl_below_light_pass": gl_ms < light_ms, "exact": exact,
                     "viewer_numpy_ms": _median_ms(replica_times["numpy"]), "viewer_gl_ms": _median_ms(replica_times["gl"])})
    _print_table(["scene", "volume", "smoothing", "NumPy ms/tick", "GL ms/tick", "GL+read-back ms",
                  "viewer NumPy ms", "viewer GL ms", "light pass ms", "exact"],
                 [[Path(r["scene"]).name, "x".join(map(str, r["size"])),
                   "none" if r["smoothing"] is None else
                   "{kernel} r{radius} f{frames}".format(**r["smoothing"]) + (f" s{r['smoothing']['spread']}" if r["smoothing"]["spread"] > 1 else ""),
                   f"{r['numpy_ms']:.2f}", f"{r['gl_ms']:.2f}", f"{r['gl_readback_ms']:.2f}",
                   f"{r['viewer_numpy_ms']:.2f}", f"{r['viewer_gl_ms']:.2f}", f"{r['light_pass_ms']:.1f}",
                   "yes" if r["exact"] else "NO"] for r in rows])
    report = {"benchmark": "gl-smoothing", "device": device, "warmup": args.warmup, "results": rows}
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps(report, indent=2)))
    print(f"\nwrote {args.out}")
    if not all(r["exact"] for r in rows):
        raise Failure("the GL smoothing's atlas differed from the server's: see the table")
    return 0
