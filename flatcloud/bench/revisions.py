"""``python -m flatcloud.bench.revisions REV``: the cell decoding and the viewer's smoothing of REV beside today's.

For before-and-after figures of a change to ``proto/cells.py`` or
``proto/smoothing.py``: both modules of git revision REV are loaded beside the
current ones (from ``git show``, in a checkout of this repository; each
imports only proto modules whose interfaces it shares with today's) and the
two are timed alternately on the same inputs, medians of ``--rounds``:

* ``decode_changes`` of every payload method but XOR, on random planes with
  a share of the cells changed (0.2 %, 1 %, 5 %), and the outputs compared;
* a viewer's tick, ``SmoothingHistory.push`` + ``atlas``, for a few windows:
  REV's history fed each packed plane unpacked as it comes (what the viewer
  did before its planes stayed packed), today's the packed plane itself, and
  the atlases compared.

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flatcloud.bench.sim import _print_table
from flatcloud.core.files import atomic_write

DECODE_CASES = [((32, 256, 256), 0.002), ((32, 256, 256), 0.05), ((128, 256, 256), 0.01)]
SMOOTHING_CASES = [((32, 64, 64), (1, 2, "box", 1)), ((32, 256, 256), (1, 3, "gaussian", 1)),
                   ((32, 256, 256), (2, 4, "gaussian", 4)), ((256, 256, 256), (1, 2, "box", 1))]


def _module_at(rev: str, path: str, name: str, folder: Path):
    """The file ``path`` of revision ``rev``, imported as module ``name``."""
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, check=True).stdout.strip()
    text = subprocess.run(["git", "-C", root, "show", f"{rev}:{path}"], capture_output=True, text=True, check=True).stdout
    file = folder / f"{name}.py"
    file.write_text(text)
    spec = importlib.util.spec_from_file_location(name, file)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module                  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


def _alternate(rounds: int, then, now) -> tuple[float, float]:
    """Medians in ms of ``then()`` and ``now()`` called in turn; their results must be equal."""
    a, b = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        x = then()
        t1 = time.perf_counter()
        y = now()
        t2 = time.perf_counter()
        if not np.array_equal(x, y):
            raise AssertionError("the two revisions disagree")
        a.append(t1 - t0)
        b.append(t2 - t1)
    return statistics.median(a) * 1e3, statistics.median(b) * 1e3


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flatcloud.bench.revisions", description=__doc__.split("\n\n")[0])
    p.add_argument("rev", help="the git revision to compare with (e.g. a commit before the change)")
    p.add_argument("--rounds", type=int, default=7, help="alternations per case (default 7)")
    p.add_argument("--out", default="out/bench/revisions.json", help="JSON output (default out/bench/revisions.json)")
    args = p.parse_args(argv)

    from flatcloud.proto import bitplanes, cells, smoothing
    from flatcloud.proto.atlas import AtlasLayout

    rows, results = [], []
    with tempfile.TemporaryDirectory(prefix="flatcloud-revisions-") as tmp:
        old_cells = _module_at(args.rev, "proto/cells.py", "flatcloud_old_cells", Path(tmp))
        old_smoothing = _module_at(args.rev, "proto/smoothing.py", "flatcloud_old_smoothing", Path(tmp))
    rng = np.random.default_rng(2)
    for shape, share in DECODE_CASES:
        base = bitplanes.pack(rng.random(shape) < 0.2)
        new = base ^ bitplanes.pack(rng.random(shape) < share)
        for method, payload in cells.CellCompressor().delta_payloads(base, new, shape[2]).items():
            if method is cells.Method.XOR:
                continue
            then, now = _alternate(args.rounds, lambda: old_cells.decode_changes(payload, shape, base),
                                   lambda: cells.decode_changes(payload, shape, base))
            what = f"decode {method.name} {share:.1%} changed"
            rows.append(["x".join(map(str, shape)), what, f"{len(payload):,} B", f"{then:.1f}", f"{now:.1f}", f"{now / then:.2f}"])
            results.append({"grid": shape, "case": what, "bytes": len(payload), "rev_ms": then, "now_ms": now})
    for shape, (radius, frames, kernel, spread) in SMOOTHING_CASES:
        nz, ny, nx = shape
        layout = AtlasLayout(nx, ny, nz)
        packed = [bitplanes.pack(rng.random(shape) < 0.2) for _ in range(frames + spread + 8)]
        old = old_smoothing.SmoothingHistory(old_smoothing.Smoothing(radius, frames, old_smoothing.SmoothingKernel(kernel), spread),
                                             bitplanes.unpack(packed[0], nx), 0)
        cur = smoothing.SmoothingHistory(smoothing.Smoothing(radius, frames, smoothing.SmoothingKernel(kernel), spread),
                                         packed[0], 0, nx)
        ticks = iter(range(1, 10**9))

        def then_tick():
            t = next(ticks)
            old.push(bitplanes.unpack(packed[t % len(packed)], nx), t)
            return old.atlas(layout)

        def now_tick():
            t = old.tick
            cur.push(packed[t % len(packed)], t)
            return cur.atlas(layout)
        then, now = _alternate(args.rounds, then_tick, now_tick)
        what = f"viewer tick {kernel} r={radius} frames={frames} spread={spread}"
        rows.append(["x".join(map(str, shape)), what, "", f"{then:.1f}", f"{now:.1f}", f"{now / then:.2f}"])
        results.append({"grid": shape, "case": what, "rev_ms": then, "now_ms": now})
    _print_table(["grid", "case", "payload", f"{args.rev[:10]} ms", "now ms", "now / then"], rows)
    atomic_write(args.out, lambda t: Path(t).write_text(json.dumps({"benchmark": "revisions", "rev": args.rev,
                                                                    "rounds": args.rounds, "results": results}, indent=2)))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
