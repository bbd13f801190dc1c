"""``flatcloud bench soak --minutes M --viewers V``: a long run, watched from outside.

Starts ``flatcloud serve`` (with its operations port) and V viewers in one
separate process, then every ``--every`` seconds records the server's RSS
and what its /metrics say (ticks, tick-time quantiles of the last 1024
ticks, skipped frames, viewers, bytes sent).  Reports tick-time percentiles,
skipped frames and RSS over time, with the RSS slope over the second half
(after warm-up) as the flatness figure.  Writes CSV (one row per sample) and
JSON.
"""

from __future__ import annotations

import csv
import json
import re
import statistics
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

from flatcloud.core.ports import ServerDidNotStart, wait_for_port_file


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--minutes", type=a.real(0, 1e6, lo_open=True), default=10.0, help="length of the run (default 10)")
    p.add_argument("--viewers", type=a.integer(1, 4096), default=16, help="viewers connected throughout (default 16)")
    p.add_argument("--every", type=a.real(0, 1e6, lo_open=True), default=10.0, help="seconds between samples (default 10)")
    p.add_argument("--out", default="out/bench/soak", help="folder for soak.csv and soak.json (default out/bench/soak)")
    p.set_defaults(run=run)


def _metric(text: str, name: str, labels: str = "") -> float:
    m = re.search(rf"^{name}{re.escape(labels)} (\S+)$", text, re.MULTILINE)
    return float(m.group(1)) if m else float("nan")


def run(args) -> int:
    import psutil

    from flatcloud.bench.sim import _print_table

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ports = out / "ports"
    ports.unlink(missing_ok=True)
    seconds = args.minutes * 60
    server = subprocess.Popen([sys.executable, "-m", "flatcloud", "serve", "--port", "0", "--ops-port", "0", "--port-file", str(ports),
                               "--max-per-ip", str(args.viewers + 8)], stdout=open(out / "server.log", "w"), stderr=subprocess.STDOUT)
    sink = None
    try:
        try:
            ws_port, ops_port = wait_for_port_file(ports, server, 60)
        except ServerDidNotStart:
            print(f"soak: the server did not start; see {out / 'server.log'}", file=sys.stderr)
            return 1
        sink = subprocess.Popen([sys.executable, "-m", "flatcloud", "bench", "stream", "--sink", f"ws://127.0.0.1:{ws_port}",
                                 str(args.viewers), str(seconds + 60)], stdout=subprocess.DEVNULL)
        proc = psutil.Process(server.pid)
        samples, t0 = [], time.monotonic()
        from tqdm import tqdm

        with tqdm(total=int(seconds), unit="s", disable=None, file=sys.stderr) as bar:
            while (elapsed := time.monotonic() - t0) < seconds:
                time.sleep(min(args.every, max(0.0, seconds - elapsed)))
                text = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
                row = {"t_s": round(time.monotonic() - t0, 1), "rss_mib": proc.memory_info().rss / 2**20,
                       "ticks": _metric(text, "flatcloud_ticks_total"), "viewers": _metric(text, "flatcloud_viewers"),
                       "skipped": _metric(text, "flatcloud_frames_skipped_total"), "bytes_sent": _metric(text, "flatcloud_bytes_sent_total"),
                       "overruns": _metric(text, "flatcloud_tick_overruns_total")}
                for q in ("0.5", "0.9", "0.99", "1.0"):
                    row[f"tick_ms_p{q}"] = _metric(text, "flatcloud_tick_seconds_quantile", f'{{quantile="{q}"}}') * 1e3
                samples.append(row)
                bar.update(int(row["t_s"]) - bar.n)
    finally:
        if sink is not None:
            sink.kill()
        server.terminate()
        server.wait(timeout=30)
    half = [s for s in samples if s["t_s"] >= seconds / 2]
    slope = float(np.polyfit([s["t_s"] / 60 for s in half], [s["rss_mib"] for s in half], 1)[0]) if len(half) >= 2 else float("nan")
    summary = {
        "minutes": args.minutes, "viewers": args.viewers, "samples": len(samples),
        "ticks": samples[-1]["ticks"], "tick_ms_p50_median": statistics.median(s["tick_ms_p0.5"] for s in samples),
        "tick_ms_p99_max": max(s["tick_ms_p0.99"] for s in samples), "tick_ms_max": max(s["tick_ms_p1.0"] for s in samples),
        "skipped_frames": samples[-1]["skipped"], "overruns": samples[-1]["overruns"], "min_viewers": min(s["viewers"] for s in samples),
        "rss_mib_first": samples[0]["rss_mib"], "rss_mib_last": samples[-1]["rss_mib"],
        "rss_mib_min": min(s["rss_mib"] for s in samples), "rss_mib_max": max(s["rss_mib"] for s in samples),
        "rss_slope_mib_per_min_second_half": slope,
    }
    with open(out / "soak.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(samples[0]))
        w.writeheader()
        w.writerows(samples)
    (out / "soak.json").write_text(json.dumps({"summary": summary, "samples": samples}, indent=2))
    _print_table(["t s", "RSS MiB", "ticks", "viewers", "skipped", "p50 ms", "p99 ms", "max ms"],
                 [[s["t_s"], f"{s['rss_mib']:.1f}", int(s["ticks"]), int(s["viewers"]), int(s["skipped"]), f"{s['tick_ms_p0.5']:.2f}",
                   f"{s['tick_ms_p0.99']:.2f}", f"{s['tick_ms_p1.0']:.2f}"] for s in samples])
    print(f"\n{summary['ticks']:.0f} ticks with {args.viewers} viewers: tick p50 {summary['tick_ms_p50_median']:.2f} ms, "
          f"p99 <= {summary['tick_ms_p99_max']:.2f} ms, max {summary['tick_ms_max']:.2f} ms; {summary['skipped_frames']:.0f} frames skipped; "
          f"RSS {summary['rss_mib_first']:.1f} -> {summary['rss_mib_last']:.1f} MiB (min {summary['rss_mib_min']:.1f}, max "
          f"{summary['rss_mib_max']:.1f}), slope over the second half {slope:+.3f} MiB/min")
    print(f"wrote {out / 'soak.csv'} and {out / 'soak.json'}")
    return 0
