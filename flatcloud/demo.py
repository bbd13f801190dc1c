"""The run behind ``flatcloud demo`` (``make demo``; flags in flatcloud.commands.demo): one server, viewers over localhost, one offline run.

Starts ``flatcloud serve`` on the built-in scene for N ticks, holding the
first tick until its four viewers are streaming (``--wait-viewers``: on a
loaded machine the processes may take longer to start than the run lasts);
two ``flatcloud watch`` processes follow it until tick N, viewer-a with the
cell codec (it runs the smoothing itself), viewer-b with the atlas codec, and
two ``flatcloud render`` processes draw frames of the same weather from two
cameras; ``flatcloud sim`` runs the same N ticks offline.  Then it checks
that both replicas and the offline atlas are byte for byte the same, prints
both codecs' bytes per tick, renders a time-lapse of the built-in recording
(``render FILE.mcap --video``), and says where the files are.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from flatcloud.core.errors import Failure
from flatcloud.core.ports import ServerDidNotStart, wait_for_port_file

START_TIMEOUT_S = 60.0
#: The demo's viewers: the server waits for all of them before its first tick.
VIEWERS = {"viewer-a": "cells", "viewer-b": "atlas"}
RENDERS = 2


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "flatcloud", *args]


def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    port_file = out / "server.port"
    port_file.unlink(missing_ok=True)
    n = args.ticks
    with open(out / "server.log", "w") as server_log:
        server = subprocess.Popen(_cli("serve", "--port", "0", "--port-file", str(port_file), "--ticks", str(n),
                                       "--wait-viewers", str(len(VIEWERS) + RENDERS), "--wait-timeout", str(START_TIMEOUT_S)),
                                  stdout=server_log, stderr=subprocess.STDOUT)
        watchers: dict[str, subprocess.Popen] = {}
        renders: dict[str, subprocess.Popen] = {}
        try:
            try:
                port, = wait_for_port_file(port_file, server, START_TIMEOUT_S)
            except ServerDidNotStart:
                server_log.flush()
                said = [ln for ln in (out / "server.log").read_text(errors="replace").splitlines() if ln.startswith("flatcloud: error:")]
                why = f": {said[-1].removeprefix('flatcloud: error: ')}" if said else ""
                print(f"demo: the server did not start{why}; see {out / 'server.log'}", file=sys.stderr)
                return 1
            url = f"ws://127.0.0.1:{port}"
            print(f"demo: server on {url}, streaming the built-in scene for {n} ticks")
            watchers = {name: subprocess.Popen(_cli("watch", url, "--until", str(n), "--name", name, "--quiet", "--codec", codec,
                                                    "--out", str(out / f"{name}.npz")), stdout=subprocess.PIPE, text=True)
                        for name, codec in VIEWERS.items()}
            # One camera above the clouds, one below; the ms light (octaves + sky) so the undersides are not black.
            cameras = {"view-a": "orbit:-60,20,0.9", "view-b": "orbit:135,-25,0.8"}
            renders = {name: subprocess.Popen(_cli("render", url, "--frames", "3", "--size", "480x360", "--camera", cam, "--mode", "ms",
                                                   "--out", str(out / f"{name}.png")), stdout=subprocess.PIPE, text=True)
                       for name, cam in cameras.items()}
            sim = subprocess.run(_cli("sim", "--ticks", str(n), "--out", str(out / "sim.npz"), "--atlas-out", str(out / "atlas.png")),
                                 capture_output=True, text=True)
            results = {name: (w.communicate(timeout=START_TIMEOUT_S + n)[0], w.returncode) for name, w in watchers.items()}
            rendered = {name: (r.communicate(timeout=START_TIMEOUT_S + n)[0], r.returncode) for name, r in renders.items()}
            server.wait(timeout=START_TIMEOUT_S)
        except subprocess.TimeoutExpired as exc:
            raise Failure(f"demo: `flatcloud {' '.join(exc.cmd[3:5])} ...` did not finish within {exc.timeout:g} s; "
                          f"see {out / 'server.log'}") from None
        finally:
            # No child outlives the demo, whatever ended it (a failure, a timeout, Ctrl-C).
            for proc in (*watchers.values(), *renders.values(), server):
                if proc.poll() is None:
                    proc.terminate()
            for proc in (*watchers.values(), *renders.values(), server):
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    if sim.returncode != 0:
        print(sim.stderr, file=sys.stderr)
        return 1
    atlases = {"sim": np.load(out / "sim.npz")["atlas"]}
    ok = True
    for name, (text, code) in results.items():
        print(f"  {name}: {text.strip()}")
        if code != 0:
            ok = False
            continue
        with np.load(out / f"{name}.npz") as f:
            atlases[name] = f["atlas"]
            if int(f["tick"]) != n:
                ok = False
                print(f"  {name} ended at tick {int(f['tick'])}, not {n}")
    same = ok and all(np.array_equal(a, atlases["sim"]) for a in atlases.values())
    print(f"demo: both viewers verified every frame's hash; at tick {n} viewer-a (cell codec), viewer-b (atlas codec) and "
          f"the offline run are {'byte-identical' if same else 'NOT identical'}")
    per_tick = {}
    for name, (text, _) in results.items():
        found = re.search(r"(\d+) B per tick", text)
        if found:
            per_tick[VIEWERS[name]] = int(found.group(1))
    if len(per_tick) == 2:
        print(f"demo: bytes per viewer per tick: cell codec {per_tick['cells']} B, atlas codec {per_tick['atlas']} B "
              f"({per_tick['atlas'] / max(1, per_tick['cells']):.1f}x less with cells)")
    for name, (text, code) in rendered.items():
        frames = [line.split(": ", 1)[1] for line in text.splitlines() if line.startswith("tick")]
        if code != 0 or len(frames) != 3:
            ok = same = False
            print(f"  {name}: render failed")
        else:
            print(f"  {name} ({cameras[name]}): {', '.join(frames)}")
    # A time-lapse of the built-in recording (flatcloud/testing/data): the weather's growth from above, from a file
    from flatcloud.testing.daemon import builtin_recording

    lapse = subprocess.run(_cli("render", str(builtin_recording()), "--frames", "20", "--every", "10", "--video", str(out / "time-lapse.webp"),
                                "--size", "480x270", "--camera", "flight", "--mode", "ms"), capture_output=True, text=True,
                           timeout=START_TIMEOUT_S * 5)
    if lapse.returncode != 0:
        same = False
        print(f"  time-lapse failed: {(lapse.stderr.strip().splitlines() or ['no output'])[-1]}")
    else:
        print("  time-lapse: the built-in recording from above, 20 frames 10 ticks apart")
    print(f"demo: files in {out}/: viewer-a.npz viewer-b.npz sim.npz atlas.png view-a_*.png view-b_*.png time-lapse.webp server.log")
    return 0 if same else 1
