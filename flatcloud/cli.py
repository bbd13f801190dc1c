"""``flatcloud`` command line.

Exit codes: 0 success, 1 failure (including a replica that ended invalid),
2 bad input (usage, scene, state file, token file or output path), 3 could
not connect or refused by the server, 4 the server could not listen (address
in use), 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from flatcloud.errors import BadInput

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130

#: Runs at least this long show a progress bar (on a terminal).
PROGRESS_MIN_TICKS = 50


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flatcloud", description="Cloud-weather simulation and streaming.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser("sim", help="run the simulation offline and write its state and atlas")
    sim.add_argument("scene", nargs="?", help="scene TOML file (default: the built-in scene)")
    sim.add_argument("--ticks", type=_positive_int, required=True, help="ticks to simulate")
    sim.add_argument("--init", metavar="STATE.npz", help="start from this state file (its tick and bits)")
    sim.add_argument("--out", metavar="STATE.npz", help="write the final state file")
    sim.add_argument("--atlas-out", metavar="FILE", help="write the final atlas image (.png/.tif keep the integers, .exr is linear float)")
    sim.add_argument("--backend", choices=("opencl", "numpy"), default="opencl", help="opencl (default) or the NumPy reference")
    sim.add_argument("--checkpoint", metavar="DIR", help="write checkpoints into DIR (every --checkpoint-every ticks and at the end)")
    sim.add_argument("--checkpoint-every", type=int, default=50, help="ticks between checkpoints (default 50)")
    sim.add_argument("--resume", metavar="DIR", help="continue from the newest valid checkpoint in DIR for --ticks more ticks")
    sim.add_argument("--checkpoint-key", metavar="FILE", help="key file of keyed checkpoint checksums (see serve --checkpoint-key)")
    sim.set_defaults(run=cmd_sim)

    serve = sub.add_parser("serve", help="run the weather daemon: simulate and stream to viewers over WebSocket")
    from flatcloud.server import daemon

    daemon.add_arguments(serve)
    serve.set_defaults(run=daemon.cmd_serve)

    watch = sub.add_parser("watch", help="headless viewer: print what a server streams, optionally save the replica")
    from flatcloud.client import watch as watch_mod

    watch_mod.add_arguments(watch)
    watch.set_defaults(run=watch_mod.cmd_watch)

    render = sub.add_parser("render", help="headless frames (PNG/EXR) of a server's stream, a scene or a state file")
    from flatcloud import render as render_mod

    render_mod.add_arguments(render)

    view = sub.add_parser("view", help="interactive window on a server's weather (needs a display)")
    render_mod.add_view_arguments(view)

    control = sub.add_parser("control", help="change a running server's weather (admin token)")
    from flatcloud.client import control as control_mod

    control_mod.add_arguments(control)

    demo = sub.add_parser("demo", help="a server and two watchers over localhost, checked against an offline run")
    from flatcloud import demo as demo_mod

    demo_mod.add_arguments(demo)
    demo.set_defaults(run=demo_mod.run)

    bench = sub.add_parser("bench", help="benchmarks: print a table and write JSON")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    from flatcloud.bench import sim as bench_sim

    bench_sim.add_arguments(bench_sub.add_parser("sim", help="per-stage tick time, OpenCL against NumPy, effect savings"))
    from flatcloud.bench import stream as bench_stream

    bench_stream.add_arguments(bench_sub.add_parser("stream", help="bytes per tick, codec throughput, server CPU against viewer count"))
    from flatcloud.bench import render as bench_render

    bench_render.add_arguments(bench_sub.add_parser("render", help="light pass and view pass ms per frame"))
    from flatcloud.bench import accuracy as bench_accuracy

    bench_accuracy.add_arguments(bench_sub.add_parser("accuracy", help="accuracy against time: slicing and ray marching against ground truth"))
    from flatcloud.bench import soak as bench_soak

    bench_soak.add_arguments(bench_sub.add_parser("soak", help="a long run with viewers: tick percentiles, skipped frames, RSS over time"))
    return parser


def cmd_sim(args) -> int:
    from flatcloud.files import check_image_path, write_image
    from flatcloud.server.scene import load_scene
    from flatcloud.server.state import load_state, save_state

    # Everything the user gave is checked before the simulation starts.
    scene = load_scene(args.scene)
    resumed = writer = key = None
    if args.checkpoint_key:
        from flatcloud.server.checkpoint import load_key

        if not (args.checkpoint or args.resume):
            raise BadInput("--checkpoint-key goes with --checkpoint or --resume")
        key = load_key(args.checkpoint_key, args.checkpoint or args.resume)
    if args.checkpoint and (args.backend != "opencl" or args.checkpoint_every < 1):
        raise BadInput("--checkpoint needs the opencl backend and --checkpoint-every >= 1")
    if args.checkpoint:
        from flatcloud.server.checkpoint import CheckpointWriter

        writer = CheckpointWriter(args.checkpoint, key)     # locked until exit: one writer per directory
    same_dir = bool(args.resume and args.checkpoint) and Path(args.resume).resolve() == Path(args.checkpoint).resolve()
    if args.resume:
        from flatcloud.server.checkpoint import resume_point

        if args.init:
            raise BadInput("--init and --resume both give a starting state; use one")
        if args.backend != "opencl":
            raise BadInput("--resume needs the opencl backend")
        resumed = writer.resume_point(scene, args.scene is not None) if same_dir else resume_point(args.resume, scene, args.scene is not None, key)
        if resumed is None:
            raise BadInput(f"{args.resume}: no valid checkpoint to resume from")
        scene = resumed.scene
    if writer is not None and not same_dir:
        writer.start_fresh(resumed.base_scene or resumed.scene if resumed else scene)
    if args.out and Path(args.out).suffix != ".npz":
        raise BadInput(f"{args.out}: state files are .npz")
    if args.atlas_out:
        check_image_path(args.atlas_out)
    state = load_state(args.init, scene) if args.init else None

    if args.backend == "opencl":
        from flatcloud.server.pipeline import Pipeline

        sim = Pipeline(scene, state)
        if resumed is not None:
            sim.restore(resumed.snapshot)
            print(f"resumed from {resumed.path} at tick {resumed.tick}")
    else:
        from flatcloud.server.sim_twin import ReferenceSimulation

        sim = ReferenceSimulation(scene, state)
    from tqdm import tqdm

    start = time.perf_counter()
    for _ in tqdm(range(args.ticks), unit="tick", disable=None if args.ticks >= PROGRESS_MIN_TICKS else True, file=sys.stderr):
        sim.step()
        if writer and sim.tick % args.checkpoint_every == 0:
            writer.write(sim)
    final_checkpoint = writer.write(sim) if writer else None
    atlas = sim.atlas()
    elapsed = time.perf_counter() - start
    final = sim.state()
    if args.out:
        save_state(args.out, final, sim.density(), atlas, scene.seed)
    if args.atlas_out:
        write_image(args.atlas_out, atlas, scene.layout.max_value)
    per_tick = f", {elapsed / args.ticks * 1e3:.2f} ms/tick" if args.ticks else ""
    print(f"{scene.source}: tick {final.tick} ({args.ticks} simulated in {elapsed:.2f} s{per_tick}, {args.backend}); "
          f"{int(final.cld.sum())} cloud cells of {scene.cells}")
    for label, path in (("state", args.out), ("atlas", args.atlas_out), ("checkpoint", final_checkpoint)):
        if path:
            print(f"  {label}: {path}")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    import logging

    from flatcloud.client.lighting import SettingsError
    from flatcloud.server.access import AccessError
    from flatcloud.server.checkpoint import CheckpointError
    from flatcloud.files import OutputError
    from flatcloud.server.scene import SceneError
    from flatcloud.server.state import StateError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)
    try:
        return args.run(args)
    except (SceneError, StateError, OutputError, SettingsError, AccessError, BadInput, CheckpointError) as exc:
        print(f"flatcloud: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("flatcloud: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
