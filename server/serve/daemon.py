"""The headless weather daemon behind ``flatcloud serve``: a service, its operations endpoints, and a clean stop.

:func:`run_daemon` starts a :class:`WeatherService` (and optionally the
/healthz and /metrics server), writes the port file, runs until ``max_ticks``
or SIGINT/SIGTERM, and stops.  It raises :class:`CannotListen` when an address
cannot be bound; the flags, messages and exit codes live in
:mod:`flatcloud.commands.serve`.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import ssl

from flatcloud.core.errors import BadInput, CannotListen
from flatcloud.server.serve.access import Tokens
from flatcloud.server.serve.ops import OpsServer
from flatcloud.server.sim.scene import Scene
from flatcloud.server.serve.service import WeatherService

log = logging.getLogger("flatcloud.server")

_ACCEPT_FAILED = "socket.accept() out of system resource"


def guard_accept_errors(stats, logger: logging.Logger = log) -> None:
    """Bound what a process out of file descriptors logs, in the running loop.

    asyncio stops accepting for a second after accept() fails with EMFILE/ENFILE (its back-off), but logs a
    traceback for every failed attempt, up to the backlog's worth each time: 3,000 tracebacks in 5 s under
    ``ulimit -n 64`` with idle connections.  Here each failure is counted (``flatcloud_rejections{reason=
    "accept_failed"}``) and logged at the per-connection rate (5 lines per 10 s, then a count); any other
    unhandled loop error still gets asyncio's default report."""
    import resource

    from flatcloud.proto.limits import LOG_LINES_PER_WINDOW, LOG_WINDOW_S
    from flatcloud.server.serve.budget import LogBudget

    budget = LogBudget(logger, LOG_LINES_PER_WINDOW, LOG_WINDOW_S, level=logging.ERROR)
    soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]

    def handler(loop: asyncio.AbstractEventLoop, context: dict) -> None:
        exc = context.get("exception")
        if context.get("message", "").startswith(_ACCEPT_FAILED) and isinstance(exc, OSError):
            stats.reject("accept_failed")
            budget.info("accept", "cannot accept connections: %s (open-file limit %d); accepting again in 1 s",
                        exc.strerror or exc, soft)
            return
        loop.default_exception_handler(context)

    asyncio.get_running_loop().set_exception_handler(handler)


def tls_context(cert: str, key: str) -> ssl.SSLContext:
    """A server TLS context from a PEM chain and key; BadInput when they cannot be loaded."""
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        raise BadInput(f"cannot load TLS certificate {cert} / key {key}: {exc}") from None
    return context


async def run_daemon(scene: Scene, *, host: str, port: int, zstd_level: int, max_ticks: int | None, max_viewers: int,
                     max_per_ip: int, tokens: Tokens | None, ssl_context: ssl.SSLContext | None, checkpoint_dir: str | None,
                     checkpoint_every: int, ops_host: str, ops_port: int | None, port_file: str | None,
                     checkpoint_key: bytes | None = None, scene_was_given: bool = True, publisher=None,
                     **service_options) -> int:
    service = WeatherService(scene, host, port, zstd_level=zstd_level, max_ticks=max_ticks, max_viewers=max_viewers,
                             max_per_ip=max_per_ip, tokens=tokens, ssl=ssl_context, checkpoint_dir=checkpoint_dir,
                             checkpoint_every=checkpoint_every, checkpoint_key=checkpoint_key, scene_was_given=scene_was_given,
                             **service_options)
    guard_accept_errors(service.stats)
    try:
        await service.start()
    except OSError as exc:          # e.g. the port is taken
        await service.stop()
        raise CannotListen(f"cannot serve on {host}:{port}: {exc}") from None
    ops = None
    sink = None
    try:
        if publisher is not None:       # serve --nats: a FramePublisher factory (server/fanout/publisher.py)
            sink = publisher(service)
            await sink.start()
            service.frame_sinks.append(sink)
        ops = await start_ops(OpsServer(service, ops_host, ops_port) if ops_port is not None else None, ops_host, ops_port)
        write_port_file(port_file, service.port, ops)
        if await until_stopped(service.finished):
            log.info("signal received: shutting down")
    finally:
        await service.stop()
        if sink is not None:
            await sink.stop()
        if ops is not None:
            await ops.stop()
    s = service.stats
    ticks = sorted(s.tick_s)
    if ticks:
        log.info("ran %d ticks (median %.2f ms, max %.2f ms, %d overruns), %d connections, %d refused", s.ticks,
                 ticks[len(ticks) // 2] * 1e3, ticks[-1] * 1e3, s.overruns, s.connects, s.rejections)
    if service.failure is not None:
        log.error("stopped because %s", service.failure)
        return 1
    return 0


async def start_ops(ops, host: str, port: int | None):
    """Start the operations endpoints ``ops`` (None: there are none) and return them.

    Raises :class:`CannotListen` when ``host:port`` cannot be bound."""
    if ops is None:
        return None
    try:
        await ops.start()
    except OSError as exc:
        raise CannotListen(f"cannot serve the operations endpoints on {host}:{port}: {exc}") from None
    return ops


def write_port_file(path: str | None, port: int, ops) -> None:
    """Once serving: the WebSocket port, and on a second line the operations port, written atomically."""
    if path:
        from pathlib import Path

        from flatcloud.core.files import atomic_write

        ports = f"{port}\n" + (f"{ops.port}\n" if ops else "")
        atomic_write(path, lambda tmp: Path(tmp).write_text(ports))


async def until_stopped(finished: asyncio.Event | None = None) -> bool:
    """Wait for SIGINT/SIGTERM (or ``finished``); True when a signal ended the wait."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    waiters = [asyncio.create_task(stop.wait())] + ([asyncio.create_task(finished.wait())] if finished is not None else [])
    await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
    for w in waiters:
        w.cancel()
    await asyncio.gather(*waiters, return_exceptions=True)
    return stop.is_set()


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message."""

    def format(self, record: logging.LogRecord) -> str:
        import json

        entry = {"ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z", "level": record.levelname.lower(),
                 "logger": record.name, "msg": record.getMessage()}
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def use_json_logs() -> None:
    """Switch every root handler to :class:`JsonFormatter` (UTC times)."""
    import time

    formatter = JsonFormatter()
    formatter.converter = time.gmtime
    for handler in logging.getLogger().handlers:
        handler.setFormatter(formatter)
