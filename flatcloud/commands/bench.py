"""``flatcloud bench NAME``: the benchmarks, each a module of flatcloud.bench (its flags and run)."""

from __future__ import annotations

from importlib import import_module

#: (CLI name, module in flatcloud.bench, help)
BENCHMARKS = (
    ("sim", "sim", "per-stage tick time, OpenCL against NumPy, effect savings"),
    ("stream", "stream", "bytes per tick, codec throughput, server CPU against viewer count"),
    ("render", "frame_time", "light pass and view pass ms per frame"),
    ("accuracy", "accuracy", "accuracy against time: slicing and ray marching against ground truth"),
    ("soak", "soak", "a long run with viewers: tick percentiles, skipped frames, RSS over time"),
    ("abuse", "abuse", "one flooding connection per kind: the tick rate and a good viewer's missed ticks"),
    ("smoothing", "smoothing", "a viewer's exact NumPy smoothing ms per tick (sums, quantisation, packing) on the built-in scene and the sky"),
    ("gl-smoothing", "gl_smoothing", "a cell-codec viewer's smoothing ms per tick, GL against NumPy, next to the light pass"),
    ("startup", "startup", "what a start costs with the build guard (cold and warm caches) against building in-process"),
    ("viewer-memory", "viewer_memory", "a cell-codec viewer's peak memory on the largest keyframes against proto/README.md's stated bound"),
    ("signing", "signing", "what the origin's Ed25519 signatures of NATS messages cost: sign and verify µs per message size"),
    ("recording", "recording", "record and replay: file bytes per tick, a recorder's cost to the daemon, seeks, start-up, many viewers"),
    ("fanout", "fanout", "origin, relays on NATS JetStream and sink viewers: origin and relay CPU, bytes published, latency"),
)


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, module, help_text in BENCHMARKS:
        import_module(f"flatcloud.bench.{module}").add_arguments(sub.add_parser(name, help=help_text))


def run(args) -> int:          # never called: each benchmark's parser sets its own run
    raise AssertionError("a benchmark sets its own run")
