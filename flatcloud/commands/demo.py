"""``flatcloud demo`` (``make demo``): a server, viewers over localhost and an offline run, checked byte for byte."""

from __future__ import annotations

from flatcloud.commands import args as a

#: The demo streams at least one tick (at 0 there is nothing to stream or compare).
MAX_DEMO_TICKS = 100_000


def add_arguments(p) -> None:
    p.add_argument("--ticks", type=a.integer(1, MAX_DEMO_TICKS), default=100, help="ticks to stream, >= 1 (default 100)")
    p.add_argument("--out", default="out/demo", help="folder for the files (default out/demo)")


def run(args) -> int:
    from flatcloud import demo

    a.directory(args.out, "--out")
    return demo.run(args)
