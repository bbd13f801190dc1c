"""Argument types shared by the commands: every number is range-checked where it enters (argparse: exit 2)."""

from __future__ import annotations

import argparse
import math

#: The most ticks one run may ask for: 2^31 keeps tick counters far from int64 overflow
#: and is over three years at 20 Hz.
MAX_TICKS = 1 << 31


def integer(lo: int | None = None, hi: int | None = None):
    """An argparse type: an integer in [lo, hi] (either end open when None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            span = f"{lo if lo is not None else '-inf'}..{hi if hi is not None else 'inf'}"
            raise argparse.ArgumentTypeError(f"expected an integer in {span}, got {text if len(text) <= 40 else text[:40] + '...'}")
        return value

    return parse


def real(lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    """An argparse type: a finite float in [lo, hi] (``lo_open``: lo itself refused)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if (lo is not None and (value < lo or (lo_open and value == lo))) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected a number {'>' if lo_open else '>='} {lo}"
                                             + (f" and <= {hi}" if hi is not None else "") + f", got {text!r}")
        return value

    return parse


ticks = integer(0, MAX_TICKS)
port = integer(0, 65535)


def writable(path: str | None, what: str) -> None:
    """Refuse an output path that cannot be written, before any work starts (BadInput names it and why)."""
    import os
    from pathlib import Path

    from flatcloud.core.errors import BadInput

    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise BadInput(f"{path}: {what} is a directory; give a file name")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise BadInput(f"{path}: {what} cannot be created: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise BadInput(f"{path}: {what} is not writable here")
    import tempfile

    try:                                # access() says yes to root everywhere, /proc included: try it
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".flatcloud-probe-"):
            pass
    except OSError as exc:
        raise BadInput(f"{path}: {what} cannot be written in {parent} ({exc.strerror})") from None


def directory(path: str | None, what: str) -> None:
    """Refuse a path that should be (or become) a directory but is a file."""
    from pathlib import Path

    from flatcloud.core.errors import BadInput

    if path is None:
        return
    p = Path(path)
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise BadInput(f"{path}: {what} must be a directory, but {p} is a file")


def integers(lo: int, hi: int):
    """An argparse type: comma-separated integers in [lo, hi], returned as the text (the benchmarks split it)."""

    one = integer(lo, hi)

    def parse(text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError("expected comma-separated integers, got nothing")
        for part in text.split(","):
            one(part.strip())
        return text

    return parse


def grid_sizes(lo: int, hi: int, max_cells: int):
    """An argparse type: comma-separated grids, each a cube side ``N`` or ``NXxNYxNZ`` (sides in [lo, hi], at most
    ``max_cells`` cells), returned as a list of (nx, ny, nz)."""

    one = integer(lo, hi)

    def parse(text: str) -> list[tuple[int, int, int]]:
        if not text.strip():
            raise argparse.ArgumentTypeError("expected comma-separated grid sizes (N or NXxNYxNZ), got nothing")
        out = []
        for part in text.split(","):
            sides = [one(s.strip()) for s in part.strip().lower().replace("×", "x").split("x")]
            if len(sides) not in (1, 3):
                raise argparse.ArgumentTypeError(f"a grid size is N (a cube) or NXxNYxNZ, got {part.strip()!r}")
            size = (sides * 3)[:3] if len(sides) == 1 else sides
            if math.prod(size) > max_cells:
                raise argparse.ArgumentTypeError(f"grid {part.strip()} is {math.prod(size)} cells, over the limit of {max_cells}")
            out.append((size[0], size[1], size[2]))
        return out

    return parse


def grid_label(size) -> str:
    """``64³`` for a cube, ``256×256×32`` otherwise."""
    nx, ny, nz = size
    return f"{nx}³" if nx == ny == nz else f"{nx}×{ny}×{nz}"


def server_urls(values) -> list[str]:
    """Server addresses (each ws://HOST:PORT or wss://HOST:PORT; comma-separated lists are split), checked as URLs
    before anything connects: BadInput names the first that is not one."""
    from urllib.parse import urlsplit

    from flatcloud.core.errors import BadInput

    urls = [u for arg in ([values] if isinstance(values, str) else values) for u in arg.split(",") if u]
    for u in urls:
        if not u.startswith(("ws://", "wss://")):
            raise BadInput(f"{u[:80]}: a server address is ws://HOST:PORT or wss://HOST:PORT")
        try:
            parts = urlsplit(u)
            parts.port                  # a port that is not a number in range raises here
        except ValueError as exc:
            raise BadInput(f"{u[:80]}: not a server address ({exc})") from None
        if not parts.hostname:
            raise BadInput(f"{u[:80]}: a server address names a host: ws://HOST:PORT")
    return urls


def add_nats_arguments(p, required: bool) -> None:
    """The NATS flags shared by ``serve`` and ``relay``."""
    from flatcloud.server.fanout.nats_stream import DEFAULT_WEATHER

    p.add_argument("--nats", required=required, metavar="URL",
                   help="NATS server(s) with JetStream, nats://HOST:PORT[,nats://...]" + ("" if required else ": publish the stream there for relays"))
    p.add_argument("--weather", default=DEFAULT_WEATHER, help=f"name of this weather's stream on NATS (default {DEFAULT_WEATHER})")
    p.add_argument("--nats-creds", metavar="FILE", help="NATS credentials file (JWT + NKey seed; needs the nkeys package)")
    p.add_argument("--nats-user", help="NATS user name (with --nats-password-file)")
    p.add_argument("--nats-password-file", metavar="FILE", help="file holding the NATS password")
    p.add_argument("--nats-token-file", metavar="FILE", help="file holding a NATS authentication token")


def add_viewer_server_arguments(p, default_port: int) -> None:
    """The flags of a server of viewers that simulates nothing (``relay``, ``replay``): where it listens, who may watch,
    TLS, the operations endpoints, logs and the port file."""
    from flatcloud.proto import limits

    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=port, default=default_port, help=f"port for viewers (default {default_port}; 0 picks a free one and logs it)")
    p.add_argument("--max-viewers", type=integer(1, 1 << 20), default=limits.MAX_VIEWERS,
                   help=f"viewers served at once (default {limits.MAX_VIEWERS})")
    p.add_argument("--max-per-ip", type=integer(1, 1 << 20), default=limits.MAX_PER_IP,
                   help=f"connections at once from one address (default {limits.MAX_PER_IP})")
    p.add_argument("--token-file", help="TOML file with viewer = [...] tokens (as for serve); without it anyone may watch")
    p.add_argument("--tls-cert", help="certificate chain (PEM) to serve wss://")
    p.add_argument("--tls-key", help="private key (PEM) of --tls-cert")
    p.add_argument("--ops-port", type=port, help="serve /healthz and Prometheus /metrics on this port (off by default; 0 picks one)")
    p.add_argument("--ops-host", default="127.0.0.1", help="address of the operations endpoints (default 127.0.0.1)")
    p.add_argument("--log-format", choices=("text", "json"), default="text", help="log lines as text (default) or one JSON object each")
    p.add_argument("--port-file", help="once serving, write the WebSocket port (and on a second line the ops port) to this file")


def viewer_server_options(args):
    """Check :func:`add_viewer_server_arguments`' flags (BadInput) and switch the logs: (tokens or None, TLS context or None)."""
    from flatcloud.core.errors import BadInput
    from flatcloud.server.serve import daemon
    from flatcloud.server.serve.access import Tokens

    if args.log_format == "json":
        daemon.use_json_logs()
    writable(args.port_file, "--port-file")
    tokens = Tokens.load(args.token_file) if args.token_file else None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise BadInput("--tls-cert and --tls-key go together")
    return tokens, daemon.tls_context(args.tls_cert, args.tls_key) if args.tls_cert else None
