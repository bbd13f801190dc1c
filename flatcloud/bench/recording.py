"""``flatcloud bench recording``: what record and replay cost (flatcloud/recording, server/replay).

Four measurements, in one run on this machine, each printed as a table and written to one JSON file:

1. **File bytes per tick, and what recording costs the daemon.**  For each scene (the built-in one and the
   sky), a ``flatcloud serve`` process; first a ``flatcloud watch --codec cells`` for ``--ticks`` ticks, then a
   ``flatcloud record`` for as many, alternated ``--rounds`` times.  The daemon's mean tick in each phase
   (``flatcloud_tick_seconds`` from its /metrics), the viewer's and the recorder's CPU per tick (their rusage),
   the recording's bytes per tick.
2. **Seek time in a long recording.**  A synthetic recording of the built-in scene (``--hours`` of weather at
   20 Hz, written as fast as the pipeline steps by ``flatcloud sim --record``, not in real time): frames as a live
   viewer gets them, a seek point every 5 s.  Then the replay's start at ``--seeks`` random ticks (the seek point's chunk, the deltas
   up to the tick, the atlas rebuilt): median and worst.
3. **Start-up.**  From process start to the port file: ``flatcloud replay`` of the sky recording against
   ``flatcloud serve`` of the sky, with the warm caches a restarted daemon has and with empty ones (every kernel
   built and probed, as on a new machine), alternated ``--rounds`` times.
4. **Many viewers on one replay.**  The replay process's CPU per tick and the atlas frames it encodes per tick
   with 1 and with 16 watchers (each a process) of the built-in recording.
"""

from __future__ import annotations

import json
import random
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write
from flatcloud.core.ports import stop_process

SCENES = {"built-in": None, "sky": "sky.toml"}


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--ticks", type=a.integer(20, 100_000), default=100, help="ticks per phase of measurement 1 (default 100)")
    p.add_argument("--rounds", type=a.integer(1, 20), default=2, help="alternations of measurements 1 and 3 (default 2)")
    p.add_argument("--hours", type=a.real(0, 24, lo_open=True), default=1.0, help="weather in the synthetic recording (default 1 h)")
    p.add_argument("--seeks", type=a.integer(1, 10_000), default=20, help="random seeks timed (default 20)")
    p.add_argument("--viewers", type=a.integer(2, 64), default=16, help="watchers of measurement 4 (default 16)")
    p.add_argument("--out", default="out/bench/recording.json", help="JSON results (default out/bench/recording.json)")
    p.set_defaults(run=run)


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "flatcloud", *args]


def _scene_path(name: str | None) -> list[str]:
    if name is None:
        return []
    from importlib import resources

    return [str(resources.files("flatcloud.server").joinpath(f"scenes/{name}"))]


def _start(args: list[str], tmp: Path, ops: bool = True, env: dict | None = None) -> tuple[subprocess.Popen, list[int]]:
    from flatcloud.core.ports import wait_for_port_file

    port_file = tmp / f"port-{time.monotonic_ns()}"
    proc = subprocess.Popen(_cmd(*args, "--port", "0", "--port-file", str(port_file), *(["--ops-port", "0"] if ops else [])),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    return proc, wait_for_port_file(port_file, proc, 120)


def _metric(ops_port: int, name: str) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(name + " ") or line.startswith(name + "{"))


def _child(args: list[str]) -> float:
    """Run a child to its end; its CPU seconds (user + system)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def bytes_and_overhead(args, tmp: Path) -> list[dict]:
    results = []
    for name, scene in SCENES.items():
        daemon, (port, ops) = _start(["serve", *_scene_path(scene)], tmp)
        url = f"ws://127.0.0.1:{port}"
        phases: dict[str, list[float]] = {"watch": [], "record": []}
        cpu: dict[str, list[float]] = {"watch": [], "record": []}
        sizes = []
        try:
            for r in range(args.rounds):
                for phase in ("watch", "record"):
                    n0, s0 = _metric(ops, "flatcloud_tick_seconds_count"), _metric(ops, "flatcloud_tick_seconds_sum")
                    if phase == "watch":
                        used = _child(_cmd("watch", url, "--codec", "cells", "--ticks", str(args.ticks), "--quiet"))
                    else:
                        out = tmp / f"{name}-{r}.mcap"
                        used = _child(_cmd("record", url, "--out", str(out), "--ticks", str(args.ticks)))
                        sizes.append(out.stat().st_size / args.ticks)
                    n1, s1 = _metric(ops, "flatcloud_tick_seconds_count"), _metric(ops, "flatcloud_tick_seconds_sum")
                    phases[phase].append((s1 - s0) / max(1, n1 - n0) * 1e3)
                    cpu[phase].append(used / args.ticks * 1e3)
        finally:
            stop_process(daemon)
        results.append({"scene": name, "daemon_tick_ms_watch": statistics.median(phases["watch"]),
                        "daemon_tick_ms_record": statistics.median(phases["record"]),
                        "viewer_cpu_ms_per_tick": statistics.median(cpu["watch"]), "recorder_cpu_ms_per_tick": statistics.median(cpu["record"]),
                        "file_bytes_per_tick": statistics.median(sizes)})
    _print_table(["scene", "daemon tick, a cell viewer (ms)", "daemon tick, a recorder (ms)", "viewer CPU ms/tick", "recorder CPU ms/tick",
                  "file B/tick"],
                 [[r["scene"], f"{r['daemon_tick_ms_watch']:.2f}", f"{r['daemon_tick_ms_record']:.2f}", f"{r['viewer_cpu_ms_per_tick']:.2f}",
                   f"{r['recorder_cpu_ms_per_tick']:.2f}", f"{r['file_bytes_per_tick']:.0f}"] for r in results])
    return results


def synthetic_recording(path: Path, ticks: int) -> float:
    """``ticks`` ticks of the built-in scene as a live cell viewer receives them, written as fast as the pipeline steps
    (``flatcloud sim --record``): the seconds it took."""
    from flatcloud.server.replay.offline import recording
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import default_scene

    t0 = time.perf_counter()
    with recording(path, Pipeline(default_scene()), "synthetic") as step:
        for _ in range(ticks):
            step()
    return time.perf_counter() - t0


def seek_times(args, tmp: Path) -> dict:
    from flatcloud.recording.format import Reader
    from flatcloud.server.replay.feeder import Feeder

    ticks = int(args.hours * 3600 * 20)
    path = tmp / "hour.mcap"
    made = synthetic_recording(path, ticks)
    rng = random.Random(1)
    times = []
    t0 = time.perf_counter()
    with Reader(path) as reader:
        feeder = Feeder(reader)
        open_s = time.perf_counter() - t0
        for n in range(args.seeks):
            target = rng.randrange(1, ticks)
            t0 = time.perf_counter()
            feeder.start(n + 1, target)
            times.append(time.perf_counter() - t0)
            assert feeder.tick == target
    out = {"ticks": ticks, "file_bytes": path.stat().st_size, "write_s": made, "open_s": open_s,
           "seek_ms_median": statistics.median(times) * 1e3, "seek_ms_max": max(times) * 1e3}
    _print_table(["recording", "file", "written in", "open (index)", "seek median", "seek worst"],
                 [[f"{ticks:,} ticks ({args.hours:g} h)", f"{out['file_bytes'] / 1e6:.1f} MB", f"{made:.0f} s", f"{open_s * 1e3:.0f} ms",
                   f"{out['seek_ms_median']:.0f} ms", f"{out['seek_ms_max']:.0f} ms"]])
    return out


def startup(args, tmp: Path) -> dict:
    sky = tmp / "sky-start.mcap"
    daemon, ports = _start(["serve", *_scene_path("sky.toml")], tmp, ops=False)
    try:
        _child(_cmd("record", f"ws://127.0.0.1:{ports[0]}", "--out", str(sky), "--ticks", "100"))
    finally:
        stop_process(daemon)
    import os

    times: dict[str, list[float]] = {"replay": [], "serve, warm caches": [], "serve, cold caches": []}
    for r in range(args.rounds):
        cold = tmp / f"caches-{r}"                      # a new machine's: every kernel built (and probed) again
        runs = (("replay", ["replay", str(sky)], None), ("serve, warm caches", ["serve", *_scene_path("sky.toml")], None),
                ("serve, cold caches", ["serve", *_scene_path("sky.toml")],
                 dict(os.environ, POCL_CACHE_DIR=str(cold / "pocl"), FLATCLOUD_CACHE_DIR=str(cold / "flatcloud"))))
        for kind, argv, env in runs:
            t0 = time.perf_counter()
            proc, _ports = _start(argv, tmp, ops=False, env=env)
            times[kind].append(time.perf_counter() - t0)
            stop_process(proc)
    out = {k: statistics.median(v) for k, v in times.items()}
    _print_table(["start to port file (sky)", "median s", "runs"], [[k, f"{v:.2f}", len(times[k])] for k, v in out.items()])
    return out


def many_viewers(args, tmp: Path) -> list[dict]:
    from flatcloud.testing.daemon import builtin_recording

    import psutil

    rows = []
    for k in (1, args.viewers):
        proc, (port, ops) = _start(["replay", str(builtin_recording()), "--loop"], tmp)
        try:
            p = psutil.Process(proc.pid)
            watchers = [subprocess.Popen(_cmd("watch", f"ws://127.0.0.1:{port}", "--ticks", "1000000", "--quiet"),
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(k)]
            time.sleep(3.0)                                  # every watcher joined
            c0, e0 = sum(p.cpu_times()[:2]), _metric(ops, "flatcloud_replay_atlas_frames_encoded_total")
            r0 = _metric(ops, "flatcloud_replay_frames_read_total")
            time.sleep(5.0)
            c1, e1, r1 = sum(p.cpu_times()[:2]), _metric(ops, "flatcloud_replay_atlas_frames_encoded_total"), _metric(ops, "flatcloud_replay_frames_read_total")
            viewers = _metric(ops, "flatcloud_viewers")
            for w in watchers:
                w.terminate()
            for w in watchers:
                w.wait()
        finally:
            stop_process(proc)
        ticks = max(1.0, r1 - r0)
        rows.append({"watchers": k, "viewers_connected": viewers, "cpu_ms_per_tick": (c1 - c0) / ticks * 1e3,
                     "atlas_encodes_per_tick": (e1 - e0) / ticks})
    _print_table(["watchers", "connected", "replay CPU ms/tick", "atlas frames encoded per tick"],
                 [[r["watchers"], int(r["viewers_connected"]), f"{r['cpu_ms_per_tick']:.2f}", f"{r['atlas_encodes_per_tick']:.2f}"] for r in rows])
    return rows


def run(args) -> int:
    with tempfile.TemporaryDirectory(prefix="flatcloud-bench-recording-") as t:
        tmp = Path(t)
        print("1. file bytes per tick, and a recorder's cost to the daemon (against a cell viewer's), alternated:")
        overhead = bytes_and_overhead(args, tmp)
        print("\n2. seeks in a long recording (synthetic, the built-in scene):")
        seeks = seek_times(args, tmp)
        print("\n3. start-up, alternated:")
        starts = startup(args, tmp)
        print("\n4. many viewers on one replay (the built-in recording):")
        viewers = many_viewers(args, tmp)
    atomic_write(args.out, lambda p: Path(p).write_text(json.dumps({"benchmark": "recording", "overhead": overhead, "seeks": seeks,
                                                                    "startup_s": starts, "viewers": viewers}, indent=2)))
    print(f"wrote {args.out}")
    return 0
