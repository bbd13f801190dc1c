"""The browser viewer's numbers in one run: fps in headless Chromium (SwiftShader WebGL2),
decode ms per tick and bytes/s, for each scene, codec (the page's ``#codec=``) and variant
(``before``: ``#skip=0&worker=0``, every slice whole and decoding on the main thread; ``after``:
the page as it is, skipping what is empty, decoding in its worker; ``every``: that page with
``#relight=0``, a light pass for every tick; ``main``: the page of another checkout, served by
its own Python, ``--baseline``), beside ``flatcloud bench render`` (moderngl on llvmpipe).

    .venv/bin/python client/web/bench/page_fps.py [--scenes default,server/scenes/sky.toml] [--codecs atlas,cells]
        [--variants before,after] [--seconds 15] [--baseline OTHER_CHECKOUT/.venv/bin/python]

Prints a table and writes out/bench/page.json.  Needs Debian's chromium and a built page (make web).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests"))
from helpers import DAEMON_START_TIMEOUT_S, wait_for_port_file  # noqa: E402

VARIANTS = {"before": "&skip=0&worker=0", "after": "", "every": "&relight=0", "main": ""}
ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--no-first-run", "--disable-quic",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def start_daemon(folder: Path, python: str, *args: str):
    """``flatcloud serve`` run by ``python`` (this checkout's or the baseline's .venv/bin/python, run in
    its checkout so that ``-m`` imports that one); returns (process, ports)."""
    port_file = folder / f"ports-{time.monotonic_ns()}"
    proc = subprocess.Popen([python, "-m", "flatcloud", "serve", "--port-file", str(port_file), *args],
                            cwd=Path(python).absolute().parents[2], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        return proc, wait_for_port_file(port_file, proc, DAEMON_START_TIMEOUT_S)
    except BaseException:
        proc.kill()
        raise


#: Gaps between the page's animation frames, recorded by a loop of our own (any page, main's too): how long
#: a camera move waits to be drawn.
GAPS = """() => { window.__gaps = []; let last = performance.now();
  const f = (t) => { window.__gaps.push(t - last); last = t; requestAnimationFrame(f); }; requestAnimationFrame(f); }"""


def percentile(values: list[float], q: int) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[q - 1] if len(values) > 1 else float("nan")


def sample(page, seconds: float) -> list[float]:
    fps = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.5)
        fps.append(page.evaluate("() => window.flatcloud.fps"))
    return fps


def open_page(browser, url: str, size: int, what: str, timeout_s: float = 180.0):
    """A ``size``² page at ``url`` once it has shown a tick and drawn a few frames (RuntimeError naming ``what``
    after ``timeout_s``); the caller closes it."""
    page = browser.new_page(viewport={"width": size, "height": size})
    try:
        page.goto(url)
        deadline = time.monotonic() + timeout_s
        while not page.evaluate("() => window.flatcloud && window.flatcloud.shownTick !== null && window.flatcloud.frames > 3"):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what}: the page showed nothing in {timeout_s:g} s")
            time.sleep(0.5)
    except BaseException:
        page.close()
        raise
    return page


def measure(browser, port: int, scene: str, codec: str, variant: str, seconds: float, size: int) -> dict:
    page = open_page(browser, f"http://127.0.0.1:{port}/#codec={codec}{VARIANTS[variant]}", size, scene)
    try:
        passes = page.evaluate("() => window.flatcloud.stats.lightPasses")
        t0 = time.monotonic()
        page.evaluate(GAPS)
        streaming = sample(page, seconds)           # light passes for new ticks, a view pass per frame
        gaps = page.evaluate("() => window.__gaps.splice(0)")[1:]
        relit = (page.evaluate("() => window.flatcloud.stats.lightPasses") - passes) / (time.monotonic() - t0)
        page.evaluate("() => { window.flatcloud.hold = true; }")
        sample(page, 1.0)
        held = sample(page, seconds / 2)            # the view pass only
        st = page.evaluate("() => window.flatcloud")
    finally:
        page.close()
    if st["error"]:
        raise RuntimeError(f"{scene} {codec} {variant}: the page says {st['error']}")
    relight = st.get("relight") or {}           # the baseline's page has none
    return {"scene": scene, "codec": st["codec"], "variant": variant, "decoder": st["decoder"], "skip": st["skip"], "image": size,
            "relit_per_s": relit, "frame_gap_ms": {"p50": percentile(gaps, 50), "p95": percentile(gaps, 95), "max": max(gaps, default=float("nan"))}, "relight_ms": relight.get("lastMs"), "load_average": os.getloadavg(),
            "last_pass": st["stats"]["last"], "density_ms": statistics.median(st["densityMs"] or [float("nan")]), "cell_ms": st["cellMs"], "atlas": st["stats"]["formats"], "fps_streaming": statistics.median(streaming[1:] or streaming),
            "fps_view_only": statistics.median(held[1:] or held), "decode_ms_delta": statistics.median(st["decodeMs"]["delta"] or [float("nan")]),
            "decode_ms_keyframe": statistics.median(st["decodeMs"]["keyframe"] or [float("nan")]),
            "compression": st["ratio"], "kib_per_s": st["bytesPerS"] / 1024, "ticks_seen": st["counts"]["deltas"] + st["counts"]["keyframes"]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default="default,server/scenes/sky.toml")
    p.add_argument("--codecs", default="atlas,cells")
    p.add_argument("--variants", default="before,after")
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--out", default="out/bench/page.json")
    p.add_argument("--baseline", metavar="PYTHON",
                   help="the Python (of another checkout, its page built) serving the 'main' variant (needed for it)")
    a = p.parse_args()
    if "main" in a.variants.split(",") and not a.baseline:
        p.error("the 'main' variant needs --baseline PYTHON (another checkout's .venv/bin/python, its page built)")
    folder = ROOT / "out" / "bench"
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=ARGS)
        for scene in a.scenes.split(","):
            scene_args = ["--port", "0", *([] if scene == "default" else [str(ROOT / scene)])]
            for codec in a.codecs.split(","):
                for variant in a.variants.split(","):
                    # a daemon of its own for each page: each meets the weather at the same age (the sky's
                    # cloud grows for minutes, and with it the work of a frame)
                    server, (port,) = start_daemon(folder, a.baseline if variant == "main" else sys.executable, *scene_args)
                    try:
                        rows.append(measure(browser, port, scene, codec, variant, a.seconds, a.size))
                        print(json.dumps(rows[-1]), flush=True)
                    finally:
                        server.terminate()
                        server.wait(timeout=30)
        browser.close()
    render = subprocess.run([sys.executable, "-m", "flatcloud", "bench", "render", "--sizes", "64", "--resolutions", str(a.size),
                             "--repeats", "3", "--out", str(folder / "render-beside-page.json")], capture_output=True, text=True)
    print(render.stdout[-3000:])
    Path(a.out).write_text(json.dumps({"page": rows, "render_stdout": render.stdout}, indent=1))
    print(f"{'scene':32} {'codec':12} {'variant':8} {'fps stream':>10} {'relit/s':>8} {'fps view':>9} {'decode delta ms':>16} "
          f"{'keyframe ms':>12} {'KiB/s':>8} {'ratio':>7} {'gap p50/p95/max ms':>20} {'load':>5}")
    for r in rows:
        relit = f"{r['relit_per_s']:.1f}"
        gap = "/".join(f"{r['frame_gap_ms'][k]:.0f}" for k in ("p50", "p95", "max"))
        print(f"{r['scene']:32} {r['codec']:12} {r['variant']:8} {r['fps_streaming']:10.1f} {relit:>8} {r['fps_view_only']:9.1f} "
              f"{r['decode_ms_delta']:16.2f} {r['decode_ms_keyframe']:12.2f} {r['kib_per_s']:8.1f} {r['compression']:7.1f} "
              f"{gap:>20} {r['load_average'][0]:5.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
