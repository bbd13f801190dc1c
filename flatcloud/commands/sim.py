"""``flatcloud sim``: the simulation offline, from the built-in scene, a scene file, a state file or a checkpoint."""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path
from typing import Any

from flatcloud.commands import args as a
from flatcloud.core.errors import EXIT_OK, BadInput

#: Runs at least this long show a progress bar (on a terminal).
PROGRESS_MIN_TICKS = 50


def add_arguments(p) -> None:
    p.add_argument("scene", nargs="?", help="scene TOML file (default: the built-in scene)")
    p.add_argument("--ticks", type=a.ticks, required=True, help="ticks to simulate from the starting state (with --init or --resume: that many more after its tick)")
    p.add_argument("--init", metavar="STATE.npz", help="start from this state file (its tick and bits)")
    p.add_argument("--out", metavar="STATE.npz", help="write the final state file")
    p.add_argument("--atlas-out", metavar="FILE", help="write the final atlas image (.png/.tif keep the integers, .exr is linear float)")
    p.add_argument("--record", metavar="FILE.mcap", help="record the run as a live cell viewer would receive it (flatcloud replay serves it)")
    p.add_argument("--backend", choices=("opencl", "numpy"), default="opencl", help="opencl (default) or the NumPy reference")
    p.add_argument("--checkpoint", metavar="DIR", help="write checkpoints into DIR (every --checkpoint-every ticks and at the end)")
    p.add_argument("--checkpoint-every", type=a.integer(1, a.MAX_TICKS), default=50, help="ticks between checkpoints (default 50)")
    p.add_argument("--resume", metavar="DIR", help="continue from the newest valid checkpoint in DIR for --ticks more ticks")
    p.add_argument("--checkpoint-key", metavar="FILE", help="key file of keyed checkpoint checksums (see serve --checkpoint-key)")
    p.add_argument("--resume-key", metavar="FILE|none", help="the key the checkpoints in --resume DIR were written with, when it is not "
                   "--checkpoint-key ('none': unkeyed); with --checkpoint NEWDIR this moves a run to a new key")


def run(args) -> int:
    from flatcloud.core.files import check_image_path, write_image
    from flatcloud.server.sim.scene import load_scene
    from flatcloud.server.sim.state import load_state, save_state

    # Everything the user gave is checked before the simulation starts.
    if args.init and args.resume:
        raise BadInput("--init and --resume both give a starting state; use one")
    if (args.resume or args.checkpoint) and args.backend != "opencl":
        raise BadInput(f"{'--resume' if args.resume else '--checkpoint'} needs the opencl backend")
    if args.out and Path(args.out).suffix != ".npz":
        raise BadInput(f"{args.out}: state files are .npz")
    a.writable(args.out, "--out")
    if args.atlas_out:
        check_image_path(args.atlas_out)
    a.writable(args.atlas_out, "--atlas-out")
    a.directory(args.checkpoint, "--checkpoint")
    if args.record and not args.record.endswith(".mcap"):
        raise BadInput(f"{args.record}: recordings are .mcap files")
    a.writable(args.record, "--record")
    scene = load_scene(args.scene)
    resumed = writer = key = None
    if args.checkpoint_key:
        from flatcloud.server.serve.checkpoint import load_key

        if not (args.checkpoint or args.resume):
            raise BadInput("--checkpoint-key goes with --checkpoint or --resume")
        key = load_key(args.checkpoint_key, args.checkpoint or args.resume)
    resume_key = key
    if args.resume_key:
        from flatcloud.server.serve.checkpoint import load_key

        if not args.resume:
            raise BadInput("--resume-key goes with --resume DIR")
        resume_key = None if args.resume_key == "none" else load_key(args.resume_key, args.resume)
    same_dir = bool(args.resume and args.checkpoint) and Path(args.resume).resolve() == Path(args.checkpoint).resolve()
    if same_dir and resume_key != key:
        raise BadInput(f"{args.checkpoint}: --resume-key differs from --checkpoint-key, and one directory holds checkpoints of one "
                       "key; write the rekeyed run to a new directory (--checkpoint NEWDIR)")
    if args.checkpoint:
        from flatcloud.server.serve.checkpoint_writer import CheckpointWriter

        writer = CheckpointWriter(args.checkpoint, key)     # locked until exit: one writer per directory
    if args.resume:
        from flatcloud.server.serve.checkpoint import resume_point

        hint = "or simulate without --resume to start over"
        resumed = writer.resume_point(scene, args.scene is not None, hint=hint) if writer is not None and same_dir \
            else resume_point(args.resume, scene, args.scene is not None, resume_key, hint=hint)
        if resumed is None:
            raise BadInput(f"{args.resume}: no valid checkpoint to resume from")
        scene = resumed.scene
    if writer is not None and not same_dir:
        writer.start_fresh(resumed.base_scene or resumed.scene if resumed else scene)
    state = load_state(args.init, scene) if args.init else None

    sim: Any            # a Pipeline or the ReferenceSimulation: the same step/atlas/state/density
    if args.backend == "opencl":
        from flatcloud.server.sim.pipeline import Pipeline

        sim = Pipeline(scene, state)
        if resumed is not None:
            sim.restore(resumed.snapshot)
            print(f"resumed from {resumed.path} at tick {resumed.tick}")
    else:
        from flatcloud.server.sim.twin import ReferenceSimulation

        sim = ReferenceSimulation(scene, state)
    from tqdm import tqdm

    start = time.perf_counter()
    with recording(args.record, sim, scene.source) as step:
        for _ in tqdm(range(args.ticks), unit="tick", disable=None if args.ticks >= PROGRESS_MIN_TICKS else True, file=sys.stderr):
            step()
            if writer is not None and sim.tick % args.checkpoint_every == 0:
                writer.write(sim)
    final_checkpoint = writer.write(sim) if writer is not None else None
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
    for label, path in (("state", args.out), ("atlas", args.atlas_out), ("checkpoint", final_checkpoint), ("recording", args.record)):
        if path:
            print(f"  {label}: {path}")
    return EXIT_OK


@contextlib.contextmanager
def recording(path: str | None, sim, source: str):
    """The step of the run: ``sim.step``, or with ``path`` one that also records (server/replay/offline.py)."""
    if path is None:
        yield sim.step
        return
    from flatcloud.server.replay.offline import recording as offline_recording

    with offline_recording(path, sim, source) as step:
        yield step
