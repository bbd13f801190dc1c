"""The weather's stream on NATS JetStream as origin and relays share it: names, headers, options, the connection.

Subjects and headers are described in :mod:`flatcloud.server.fanout.publisher`; the relay's side is
:mod:`flatcloud.server.fanout.relay`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
from dataclasses import dataclass
from typing import Any, Callable

from flatcloud.core.errors import BadInput
from flatcloud.proto.messages import Codec

log = logging.getLogger("flatcloud.server")

DEFAULT_WEATHER = "default"
#: a codec's token in subjects and in per-codec counters: ``flatcloud.<weather>.<token>.key``
CODEC_TOKENS = {Codec.ATLAS: "atlas", Codec.CELLS: "cells"}
TOKEN_CODECS = {token: codec for codec, token in CODEC_TOKENS.items()}
RECONNECT_WAIT_S = 0.25
FIRST_CONNECT_TIMEOUT_S = 5.0
ERROR_LOG_EVERY_S = 10.0
WEATHER_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

H_EPOCH, H_TICK, H_BASE, H_SENT = "Flatcloud-Epoch", "Flatcloud-Tick", "Flatcloud-Base", "Flatcloud-Sent"
H_WEATHER = "Flatcloud-Weather"     # first tick of the weather a frame was encoded under (a meta's SceneUpdate.tick)


def check_weather(name: str) -> str:
    if not WEATHER_NAME.match(name):
        raise BadInput(f"weather name {name[:80]!r}: use 1..64 letters, digits, '-' or '_' (it names a NATS subject and stream)")
    return name


def stream_name(weather: str) -> str:
    return "FLATCLOUD_" + weather.upper().replace("-", "_")


def subject(weather: str, *parts: str | int) -> str:
    return ".".join(("flatcloud", weather, *map(str, parts)))


@dataclass(frozen=True)
class NatsOptions:
    """Where NATS is and how to log in (any of: a .creds file, user and password, a token; or nothing)."""

    servers: tuple[str, ...]
    creds: str | None = None
    user: str | None = None
    password: str | None = None
    token: str | None = None

    def check(self) -> "NatsOptions":
        for url in self.servers:
            if not re.match(r"^(nats|tls|ws|wss)://[^\s/]+$", url):
                raise BadInput(f"--nats {url[:80]!r}: expected nats://HOST:PORT (several separated by commas)")
        if self.creds is not None:
            from pathlib import Path

            if not Path(self.creds).is_file():
                raise BadInput(f"--nats-creds {self.creds}: no such file")
            from importlib.util import find_spec

            if find_spec("nkeys") is None:
                raise BadInput(f"--nats-creds {self.creds}: a credentials file needs the nkeys package (pip install nkeys)")
        if (self.user is None) != (self.password is None):
            raise BadInput("--nats-user and --nats-password go together")
        return self

    @classmethod
    def from_args(cls, args) -> "NatsOptions":
        password = None
        if args.nats_password_file:
            from pathlib import Path

            try:
                password = Path(args.nats_password_file).read_text().strip()
            except OSError as exc:
                raise BadInput(f"--nats-password-file {args.nats_password_file}: {exc.strerror}") from None
        token = None
        if args.nats_token_file:
            from pathlib import Path

            try:
                token = Path(args.nats_token_file).read_text().strip()
            except OSError as exc:
                raise BadInput(f"--nats-token-file {args.nats_token_file}: {exc.strerror}") from None
        servers = tuple(s.strip() for s in args.nats.split(",") if s.strip())
        return cls(servers, args.nats_creds, args.nats_user, password, token).check()


async def connect(opts: NatsOptions, name: str, error_hook: Callable[[Exception], None] | None = None, **callbacks: Any):
    """A nats-py client that reconnects for ever (a restarted nats-server is found again); ``error_hook`` sees every
    asynchronous error (a slow consumer's dropped messages among them) before it is logged."""
    import nats

    kw: dict[str, Any] = {"reconnect_time_wait": RECONNECT_WAIT_S}
    if opts.creds:
        kw["user_credentials"] = opts.creds
    if opts.user is not None:
        kw["user"], kw["password"] = opts.user, opts.password
    if opts.token is not None:
        kw["token"] = opts.token

    last = {"logged": 0.0, "quiet": 0}

    async def on_error(exc: Exception) -> None:      # while NATS is away this fires at every retry: one line per 10 s
        import time

        if error_hook is not None:
            error_hook(exc)
        now = time.monotonic()
        if now - last["logged"] < ERROR_LOG_EVERY_S:
            last["quiet"] += 1
            return
        more = f" (and {last['quiet']} more since)" if last["quiet"] else ""
        last["logged"], last["quiet"] = now, 0
        log.warning("NATS (%s): %s: %s%s", name, type(exc).__name__, exc, more)

    # Reconnects are retried for ever once connected, so the first connection has its own deadline.
    nc = nats.NATS()
    try:
        await asyncio.wait_for(nc.connect(list(opts.servers), name=name, allow_reconnect=True, max_reconnect_attempts=-1,
                                          connect_timeout=5, error_cb=on_error, **kw,
                                          **callbacks), FIRST_CONNECT_TIMEOUT_S)
    except asyncio.TimeoutError:
        with contextlib.suppress(Exception):
            await nc.close()
        raise ConnectionRefusedError(f"no answer within {FIRST_CONNECT_TIMEOUT_S:g} s") from None
    return nc


async def ensure_stream(js, weather: str, retention_s: float) -> None:
    """Create (or bring up to date) the weather's stream: last values per subject, everything aged out after retention_s."""
    from nats.js.api import DiscardPolicy, StorageType, StreamConfig
    from nats.js.errors import BadRequestError

    config = StreamConfig(name=stream_name(weather), subjects=[subject(weather, ">")], max_msgs_per_subject=1,
                          max_age=retention_s, storage=StorageType.FILE, discard=DiscardPolicy.OLD, allow_direct=True)
    try:
        await js.add_stream(config)
    except BadRequestError:          # it exists with another configuration (another retention): update it
        await js.update_stream(config)
