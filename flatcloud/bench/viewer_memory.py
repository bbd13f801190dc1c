"""``flatcloud bench viewer-memory``: a cell-codec viewer's peak memory on the largest frames, beside its stated bound.

proto/README.md ("Viewer memory") states what a viewer holds and what a frame
adds at its peak, as a function of the grid and the smoothing window
(proto/memory.py evaluates it).  The frames of each case are made here and applied in a fresh process
(``python -m flatcloud.bench.viewer_memory CASE FRAMES``), so that nothing
allocated to make them counts:

1. a :class:`~flatcloud.client.cell_replica.CellReplica` applies a first
   keyframe of the scene (the viewer in its steady state, what it *holds*);
2. the peak counters are reset (Linux's ``clear_refs`` for the resident set,
   ``tracemalloc`` for the buffers NumPy and Python allocate);
3. the second frame arrives as wire bytes: it is parsed (proto/messages.py)
   and applied.

Reported: the resident set's growth to its peak and tracemalloc's peak, each
against the stated bound of the frame (held + frame peak + the frame's bytes
twice), and the seconds the frame took.  The cases: the issue's keyframe bomb
(a keyframe of empty planes, a few tens of kB, at 512×512×128 with frames 16
and spread 16), the same window with the gaussian kernel, the bomb on the
largest grid (512³), and keyframes of random clouds on smaller grids.  Prints a table and writes JSON.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write

#: name: (nz, ny, nx, kernel, radius, frames, spread, planes) with planes "empty" or "random".
CASES: dict[str, tuple[int, int, int, str, int, int, int, str]] = {
    "bomb 512x512x128 box": (128, 512, 512, "box", 1, 16, 16, "empty"),
    "bomb 512x512x128 gaussian r2": (128, 512, 512, "gaussian", 2, 16, 16, "empty"),
    "bomb 512x512x512 box": (512, 512, 512, "box", 1, 16, 16, "empty"),
    "random 64x256x256 box r3": (64, 256, 256, "box", 3, 4, 4, "random"),
    "random 32x256x256 no spread": (32, 256, 256, "box", 1, 2, 1, "random"),
}


VIEWERS = ("python", "page", "page-worker", "page-main")
PAGE = Path(__file__).resolve().parents[2] / "client" / "web"


def add_arguments(p) -> None:
    p.add_argument("cases", nargs="*", metavar="CASE",
                   help=f"cases to run (default: all of {', '.join(CASES)})")
    p.add_argument("--viewer", choices=VIEWERS + ("both",), default="both",
                   help="python: client/cell_replica.py; page: the page's decoder (client/web/src/decoder.js, the code its "
                        "worker and its main thread run) under node; page-worker, page-main: the same in Chromium (Debian's "
                        "chromium and playwright), in the page's worker or on its main thread; both (default): python and page")
    p.add_argument("--out", default="out/bench/viewer_memory.json", help="JSON output (default out/bench/viewer_memory.json)")
    p.set_defaults(run=run)


def measure(case: str, viewer: str = "python") -> dict[str, Any]:
    """One case: its frames made here, applied in a fresh process (see :func:`_child`, or the page's
    client/web/bench/viewer_memory.mjs under node), whose figures come back."""
    import pickle
    import shutil
    import tempfile

    scene, frames = _frames(case)
    frame_bytes = len(frames[1])
    with tempfile.TemporaryDirectory(prefix="flatcloud-viewer-memory-") as tmp:
        if viewer == "python":
            path = Path(tmp) / "frames.pickle"
            path.write_bytes(pickle.dumps((scene, frames)))
            command = [sys.executable, "-m", "flatcloud.bench.viewer_memory", case, str(path)]
        elif viewer in ("page-worker", "page-main"):
            result = _chromium(viewer.removeprefix("page-"), scene, frames, Path(tmp))
            command = None
        else:
            from flatcloud.core.errors import MissingExtra

            node = shutil.which("node")
            if node is None:
                raise MissingExtra("the page's viewer runs under node, which is not on PATH")
            path = _write_page_frames(Path(tmp) / "frames.bin", scene, frames)
            command = [node, "--expose-gc", "--max-old-space-size=8192", str(PAGE / "bench" / "viewer_memory.mjs"), str(path)]
        del frames
        if command is not None:
            done = subprocess.run(command, capture_output=True, text=True, timeout=1800)
            if done.returncode != 0:
                from flatcloud.core.errors import Failure

                said = [ln for ln in done.stderr.splitlines() if ln.strip()]
                raise Failure(f"viewer-memory case {case!r} ({viewer}) failed (exit {done.returncode}): {said[-1] if said else 'no output'}")
            result = json.loads(done.stdout.splitlines()[-1])
    if viewer != "python":
        from flatcloud.proto import memory

        assert scene.cells is not None
        bound = memory.cell_viewer(scene.layout, scene.cells, scene.effects, page=True)
        result.update(case=case, grid=list(CASES[case][:3]), window=dict(zip(("kernel", "radius", "frames", "spread"), CASES[case][3:7])),
                      planes=CASES[case][7], frame_bytes=frame_bytes, held_bound=bound.held, frame_bound=bound.peak(frame_bytes),
                      bound_parts=bound.parts, traced_peak=None)
    return {**result, "viewer": viewer}


def run(args) -> int:
    from flatcloud.core.errors import BadInput

    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        raise BadInput(f"unknown case {unknown[0]!r}; the cases are: {', '.join(CASES)}")
    results = []
    viewers = ("python", "page") if args.viewer == "both" else (args.viewer,)
    for case in args.cases or list(CASES):
        for viewer in viewers:
            print(f"measuring {case} ({viewer}) ...", flush=True)
            results.append(measure(case, viewer))
    mib = 1 << 20
    traced = lambda r, f: "-" if r["traced_peak"] is None else f(r)  # noqa: E731
    _print_table(["case", "viewer", "frame kB", "held MiB (bound)", "peak RSS MiB", "RSS growth MiB", "traced peak MiB", "bound MiB",
                  "RSS / bound", "traced / bound", "s"],
                 [[r["case"], r["viewer"], f"{r['frame_bytes'] / 1e3:.0f}", f"{r['held_bound'] / mib:.0f}",
                   f"{r['rss_peak'] / mib:.0f}", f"{r['rss_growth'] / mib:.0f}", traced(r, lambda r: f"{r['traced_peak'] / mib:.0f}"),
                   f"{r['frame_bound'] / mib:.0f}", f"{r['rss_growth'] / r['frame_bound']:.2f}",
                   traced(r, lambda r: f"{r['traced_peak'] / r['frame_bound']:.2f}"), f"{r['seconds']:.1f}"] for r in results])
    atomic_write(args.out, lambda tmp: Path(tmp).write_text(json.dumps({"benchmark": "viewer-memory", "results": results},
                                                                          indent=2)))
    print(f"\nwrote {args.out}")
    return 0


# -- the page in Chromium --------------------------------------------------------------------

def _write_page_frames(path: Path, scene, frames: list[bytes]) -> Path:
    """What the page's probes read: u32-LE-length-prefixed Frames, a cell-codec Welcome of ``scene``, then ``frames``."""
    from flatcloud.proto import messages

    welcome = messages.encode(messages.Welcome(scene, 1, "bench", messages.PROTOCOL_VERSION, messages.Codec.CELLS))
    path.write_bytes(b"".join(len(f).to_bytes(4, "little") + f for f in (welcome, *frames)))
    return path


def _chromium(where: str, scene, frames: list[bytes], folder: Path) -> dict[str, Any]:
    """The page's decoder in Chromium (``where``: "worker" or "main"), on client/web/bench/memory_harness: the
    first keyframe applied, then the resident set of every Chromium process sampled every 5 ms while the second
    is parsed and applied.  ``rss_growth``: of their sum to its peak; ``rss_peak``: the page's renderer process
    (its worker runs there too); ``chromium_rss_peak``: all of Chromium's processes."""
    import functools
    import http.server
    import shutil
    import threading

    import psutil

    from flatcloud.core.errors import MissingExtra

    chromium, node = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("node")
    if chromium is None or node is None:
        raise MissingExtra("the page in Chromium needs Debian's chromium and node on PATH")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise MissingExtra("the page in Chromium needs playwright (the test extra)") from None
    site = folder / "site"
    subprocess.run([node, str(PAGE / "bench" / "memory_harness" / "build.mjs"), str(site)], check=True, capture_output=True, timeout=120)
    _write_page_frames(site / "frames.bin", scene, frames)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    handler.log_message = lambda *a: None  # type: ignore[attr-defined]
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    me = psutil.Process()

    def chromium_rss() -> tuple[int, int]:
        """The resident sets of Chromium's processes: their sum, and the largest (the page's renderer)."""
        sizes = []
        for proc in me.children(recursive=True):
            try:
                if "chrom" in proc.name():
                    sizes.append(proc.memory_info().rss)
            except psutil.Error:
                pass
        return sum(sizes), max(sizes, default=0)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--js-flags=--expose-gc", "--no-first-run",
                                                                         "--disable-background-networking", "--disable-component-update"])
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{server.server_port}/index.html")
            ran = page.evaluate(f"prepare({where!r})")
            page.evaluate("globalThis.gc && gc()")
            time.sleep(0.5)
            base, renderer_base = chromium_rss()
            peak, renderer_peak = [base], [renderer_base]
            done = threading.Event()

            def sample() -> None:
                while not done.is_set():
                    both, one = chromium_rss()
                    peak[0], renderer_peak[0] = max(peak[0], both), max(renderer_peak[0], one)
                    time.sleep(0.005)
            sampler = threading.Thread(target=sample)
            sampler.start()
            try:
                out = page.evaluate("second()")
            finally:
                done.set()
                sampler.join()
            browser.close()
    finally:
        server.shutdown()
    return {"rss_growth": peak[0] - base, "rss_peak": renderer_peak[0], "rss_base": renderer_base, "chromium_rss_peak": peak[0],
            "seconds": out["seconds"], "density_bytes": out["density"], "decoder": ran}


# -- the child -----------------------------------------------------------------------------

def _rss(field: str) -> int:
    """VmRSS or VmHWM of this process, in bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def _frames(case: str):
    """The scene, and two keyframes (ticks 100 and 200) as wire bytes, with their true atlas hashes."""
    import numpy as np

    from flatcloud.proto import bitplanes, cells
    from flatcloud.proto import messages
    from flatcloud.proto.atlas import AtlasLayout
    from flatcloud.proto.cell_stream import StepRule, history_from_keyframe
    from flatcloud.proto.delta import atlas_hash

    nz, ny, nx, kernel, radius, frames, spread, kind = CASES[case]
    layout = AtlasLayout(nx, ny, nz)
    settings = messages.CellSettings(radius, frames, kernel, spread)
    scene = messages.SceneSummary(layout, 20.0, ("smoothing",), cells=settings)
    rule = StepRule.of(settings, scene.effects, nz)
    shape = (nz, ny, nx)
    state = cells.SpreadState(3 * spread - 2, 3 * spread - 2, 3 * spread - 2, None) if spread > 1 else None
    count = cells.keyframe_planes(frames, state)
    out = []
    for tick, seed in ((100, 1), (200, 2)):
        if kind == "empty":
            planes = [np.zeros(bitplanes.plane_shape(shape), np.uint32)] * count
        else:
            rng = np.random.default_rng(seed)
            planes = [bitplanes.pack(rng.random(shape) < 0.2) for _ in range(count)]
        payload = cells.CellCompressor().keyframe(planes, [[0] * nz] * (count - 1), nx, state)
        key = cells.CellKeyframe(tuple(planes), state)
        atlas = history_from_keyframe(rule, key, tick, nx).atlas(layout)
        out.append(messages.encode(messages.CellKeyframe(tick, payload, atlas_hash(atlas))))
        del planes, key, atlas
    return scene, out


def _child(case: str, frames: Path) -> dict[str, Any]:
    import gc
    import pickle
    import tracemalloc

    from flatcloud.client.cell_replica import CellReplica
    from flatcloud.proto import limits, memory
    from flatcloud.proto import messages

    scene, (first, second) = pickle.loads(frames.read_bytes())

    def keyframe(data: bytes) -> messages.CellKeyframe:
        msg = messages.decode(data, limits.MAX_FRAME_BYTES)
        assert isinstance(msg, messages.CellKeyframe)
        return msg

    gc.collect()
    replica = CellReplica(scene.layout, scene)
    if not replica.apply(keyframe(first)).hash_ok:
        raise RuntimeError("the first keyframe did not hash right")
    gc.collect()
    tracemalloc.start()
    Path("/proc/self/clear_refs").write_text("5")          # VmHWM := VmRSS
    base_rss, base_traced = _rss("VmRSS"), tracemalloc.get_traced_memory()[0]
    t0 = time.perf_counter()
    applied = replica.apply(keyframe(second))
    seconds = time.perf_counter() - t0
    traced_peak = tracemalloc.get_traced_memory()[1] - base_traced
    rss_peak = _rss("VmHWM")
    rss_growth = rss_peak - base_rss
    tracemalloc.stop()
    if not applied.hash_ok:
        raise RuntimeError("the second keyframe did not hash right")
    assert scene.cells is not None
    bound = memory.cell_viewer(scene.layout, scene.cells, scene.effects)
    return {"case": case, "grid": list(CASES[case][:3]), "window": dict(zip(("kernel", "radius", "frames", "spread"), CASES[case][3:7])),
            "planes": CASES[case][7], "frame_bytes": len(second), "held_bound": bound.held,
            "frame_bound": bound.peak(len(second)), "bound_parts": bound.parts,
            "rss_growth": rss_growth, "rss_peak": rss_peak, "traced_peak": traced_peak, "seconds": seconds}


if __name__ == "__main__":
    print(json.dumps(_child(sys.argv[1], Path(sys.argv[2]))))
