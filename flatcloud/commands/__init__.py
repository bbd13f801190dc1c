"""``flatcloud`` command line: the parser, one module per command, and the one place errors become exit codes.

Each ``flatcloud.commands.<name>`` module holds its command's flags
(``add_arguments``), its printing and its ``run(args) -> int``.  The library
modules they call raise :class:`flatcloud.core.errors.FlatcloudError` subclasses;
:func:`main` prints the message and exits with the class's ``exit_code``
(0 success, 1 failure, 2 bad input, 3 could not connect or refused by the
server, 4 the server could not listen, 130 interrupted).
"""

from __future__ import annotations

import argparse
import logging
import sys
from importlib import import_module

from flatcloud.core.errors import EXIT_BAD_INPUT, EXIT_INTERRUPTED, FlatcloudError

#: (command, help) in the order ``flatcloud --help`` lists them; each is a module here.
COMMANDS = (
    ("sim", "run the simulation offline and write its state and atlas"),
    ("serve", "run the weather daemon: simulate and stream to viewers over WebSocket"),
    ("relay", "serve viewers an origin's stream from NATS JetStream (fan-out past one machine)"),
    ("record", "write the stream a viewer receives to a recording (MCAP)"),
    ("replay", "serve a recording as a daemon, no OpenCL (the same protocol as serve)"),
    ("watch", "headless viewer: print what a server streams, optionally save the replica"),
    ("render", "headless frames (PNG/EXR) of a server's stream, a scene or a state file"),
    ("view", "interactive window on a server's weather (needs a display)"),
    ("control", "change a running server's weather (admin token)"),
    ("demo", "a server and two watchers over localhost, checked against an offline run"),
    ("bench", "benchmarks: print a table and write JSON"),
    ("conformance", "hold a cell-codec viewer (a child process) to the protocol: the vectors, then a live stream"),
    ("doctor", "what this host's OpenCL and OpenGL offer, what flatcloud picks and why (probes every build)"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flatcloud", description="Cloud-weather simulation and streaming.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text in COMMANDS:
        module = import_module(f"flatcloud.commands.{name}")
        p = sub.add_parser(name, help=help_text)
        module.add_arguments(p)
        if p.get_default("run") is None:
            p.set_defaults(run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:           # usage errors (2, already printed) and --help (0) return like any command
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)
    try:
        return args.run(args)
    except FlatcloudError as exc:
        print(f"flatcloud: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("flatcloud: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
