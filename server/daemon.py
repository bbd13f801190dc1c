"""``flatcloud serve``: the headless weather daemon."""

from __future__ import annotations

import asyncio
import logging
import signal
import ssl

from flatcloud.errors import BadInput
from flatcloud.proto import limits
from flatcloud.server.access import Tokens
from flatcloud.server.scene import load_scene
from flatcloud.server.service import WeatherService

log = logging.getLogger("flatcloud.server")


def add_arguments(p) -> None:
    p.add_argument("scene", nargs="?", help="scene TOML file (default: the built-in scene)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one and logs it)")
    p.add_argument("--zstd-level", type=int, default=1, help=f"zstd level of keyframes and deltas, {limits.MIN_ZSTD_LEVEL}..{limits.MAX_ZSTD_LEVEL} (default 1)")
    p.add_argument("--ticks", type=int, default=None, help="stop after this many ticks (default: run until SIGINT/SIGTERM)")
    p.add_argument("--max-viewers", type=int, default=limits.MAX_VIEWERS, help=f"viewers served at once (default {limits.MAX_VIEWERS})")
    p.add_argument("--checkpoint", metavar="DIR", help="write checkpoints here and resume from the newest valid one on start")
    p.add_argument("--checkpoint-every", type=int, default=100, help="ticks between checkpoints (default 100; one more on shutdown)")
    p.add_argument("--checkpoint-key", metavar="FILE", help="key file (16+ random bytes, mode 600, outside DIR): checkpoints carry a "
                   "keyed checksum and files without it are refused")
    p.add_argument("--token-file", help="TOML file with viewer = [...] and admin = [...] tokens; without it anyone may watch")
    p.add_argument("--tls-cert", help="certificate chain (PEM) to serve wss://")
    p.add_argument("--tls-key", help="private key (PEM) of --tls-cert")
    p.add_argument("--max-per-ip", type=int, default=limits.MAX_PER_IP, help=f"connections at once from one address (default {limits.MAX_PER_IP})")
    p.add_argument("--ops-port", type=int, help="serve /healthz and Prometheus /metrics on this port (off by default; 0 picks one)")
    p.add_argument("--ops-host", default="127.0.0.1", help="address of the operations endpoints (default 127.0.0.1)")
    p.add_argument("--log-format", choices=("text", "json"), default="text", help="log lines as text (default) or one JSON object each")
    p.add_argument("--port-file", help="once serving, write the WebSocket port (and on a second line the ops port) to this file")


async def serve(args) -> int:
    scene = load_scene(args.scene)
    try:
        limits.check_zstd_level(args.zstd_level)
    except ValueError as exc:
        raise BadInput(f"--zstd-level: {exc}") from None
    if args.checkpoint_every < 1:
        raise BadInput(f"--checkpoint-every must be >= 1, got {args.checkpoint_every}")
    checkpoint_key = None
    if args.checkpoint_key:
        from flatcloud.server.checkpoint import load_key

        if not args.checkpoint:
            raise BadInput("--checkpoint-key goes with --checkpoint DIR")
        checkpoint_key = load_key(args.checkpoint_key, args.checkpoint)
    tokens = Tokens.load(args.token_file) if args.token_file else None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise BadInput("--tls-cert and --tls-key go together")
    context = None
    if args.tls_cert:
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        try:
            context.load_cert_chain(args.tls_cert, args.tls_key)
        except (OSError, ssl.SSLError) as exc:
            raise BadInput(f"cannot load TLS certificate {args.tls_cert} / key {args.tls_key}: {exc}") from None
    service = WeatherService(scene, args.host, args.port, zstd_level=args.zstd_level, max_ticks=args.ticks,
                             max_viewers=args.max_viewers, max_per_ip=args.max_per_ip, tokens=tokens, ssl=context,
                             checkpoint_dir=args.checkpoint, checkpoint_every=args.checkpoint_every,
                             checkpoint_key=checkpoint_key, scene_was_given=args.scene is not None)
    await service.start()
    ops = None
    if args.ops_port is not None:
        from flatcloud.server.ops import OpsServer

        ops = OpsServer(service, args.ops_host, args.ops_port)
        await ops.start()
    if args.port_file:
        from pathlib import Path

        from flatcloud.files import atomic_write

        ports = f"{service.port}\n" + (f"{ops.port}\n" if ops else "")
        atomic_write(args.port_file, lambda tmp: Path(tmp).write_text(ports))
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    waiters = [asyncio.create_task(stop.wait()), asyncio.create_task(service.finished.wait())]
    await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
    for w in waiters:
        w.cancel()
    if stop.is_set():
        log.info("signal received: shutting down")
    await service.stop()
    if ops is not None:
        await ops.stop()
    s = service.stats
    ticks = sorted(s.tick_s)
    if ticks:
        log.info("ran %d ticks (median %.2f ms, max %.2f ms, %d overruns), %d connections, %d refused", s.ticks,
                 ticks[len(ticks) // 2] * 1e3, ticks[-1] * 1e3, s.overruns, s.connects, s.rejections)
    return 0


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message."""

    def format(self, record: logging.LogRecord) -> str:
        import json

        entry = {"ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z", "level": record.levelname.lower(),
                 "logger": record.name, "msg": record.getMessage()}
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def cmd_serve(args) -> int:
    if args.log_format == "json":
        import time as _time

        formatter = JsonFormatter()
        formatter.converter = _time.gmtime
        for handler in logging.getLogger().handlers:
            handler.setFormatter(formatter)
    try:
        return asyncio.run(serve(args))
    except OSError as exc:          # e.g. the port is taken
        log.error("cannot serve on %s:%s: %s", args.host, args.port, exc)
        return 4
