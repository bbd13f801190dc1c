"""Where one frame of the page goes: ms by part (tile upload, brick maxima, light-pass plan, light
pass GL, view-pass plan, view pass GL), with the page's ``#profile=1`` (the renderer waits for the
GPU after each part with a one-texel read, so GL time lands in the part that asked for it).  Frames
that ran a light pass and frames that did not are summed apart (medians over the frames seen).

    .venv/bin/python client/web/bench/profile_frame.py [--scene server/scenes/sky.toml] [--codecs atlas,cells]
        [--seconds 15] [--fragment '&skip=0']

Prints a table and writes out/bench/profile.json.  Needs Debian's chromium and a built page (make web).
The syncs cost time of their own: the frame rates are page_fps.py's, not these.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import start_daemon  # noqa: E402
from page_fps import ARGS, open_page  # noqa: E402

PARTS = ("upload", "maxima", "plan", "light", "viewPlan", "view", "frame")


def median_split(frames: list[dict]) -> dict:
    return {p: statistics.median(f[p] for f in frames) if frames else float("nan") for p in PARTS} | {"frames": len(frames)}


def profile(browser, port: int, codec: str, seconds: float, size: int, fragment: str) -> dict:
    page = open_page(browser, f"http://127.0.0.1:{port}/#profile=1&codec={codec}{fragment}", size, codec)
    try:
        page.evaluate("() => { window.flatcloud.profile.length = 0; }")
        time.sleep(seconds)
        st = page.evaluate("() => window.flatcloud")
    finally:
        page.close()
    if st["error"]:
        raise RuntimeError(f"{codec}: the page says {st['error']}")
    frames = st["profile"]
    return {"codec": st["codec"], "fragment": fragment, "lit": median_split([f for f in frames if f["lit"]]),
            "unlit": median_split([f for f in frames if not f["lit"]]), "last_pass": st["stats"]["last"],
            "relight": st.get("relight")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="server/scenes/sky.toml", help="a scene file, or 'default' for the built-in one")
    p.add_argument("--codecs", default="atlas,cells")
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--fragment", default="", help="more of the page's fragment, e.g. '&skip=0'")
    p.add_argument("--out", default="out/bench/profile.json")
    a = p.parse_args()
    folder = ROOT / "out" / "bench"
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=ARGS)
        server, (port,) = start_daemon(folder, "--port", "0", *([] if a.scene == "default" else [a.scene]))
        try:
            for codec in a.codecs.split(","):
                rows.append(profile(browser, port, codec, a.seconds, a.size, a.fragment))
                print(json.dumps(rows[-1]), flush=True)
        finally:
            server.terminate()
            server.wait(timeout=30)
        browser.close()
    Path(a.out).write_text(json.dumps({"scene": a.scene, "rows": rows}, indent=1))
    print(f"{'codec':12} {'frames':>11} " + " ".join(f"{p:>9}" for p in PARTS) + "   (median ms)")
    for r in rows:
        for kind in ("lit", "unlit"):
            s = r[kind]
            print(f"{r['codec']:12} {kind + ' ' + str(s['frames']):>11} " + " ".join(f"{s[p]:9.1f}" for p in PARTS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
