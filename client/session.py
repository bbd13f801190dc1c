"""A viewer's connection to a flatcloud server: the asyncio driver of the sans-I/O session.

``StreamViewer(url).updates()`` yields one :class:`Update` per frame applied
to the atlas replica: an :class:`~flatcloud.client.replica.AtlasReplica` for
the atlas codec, a :class:`~flatcloud.client.cell_replica.CellReplica` for the
cell codec (the viewer offers ``codecs``, both by default, cells preferred;
the server's Welcome says which it picked).  It verifies every frame's hash, asks for a keyframe by
itself when one fails, and reconnects with backoff when the connection drops
(a new connection always starts from a keyframe, so a stale baseline is never
applied).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass

import websockets
from websockets.asyncio.client import connect

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.cell_replica import max_frame_bytes as cell_max_frame
from flatcloud.client.replica import AtlasReplica
from flatcloud.core.errors import Refused
from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.proto.delta import atlas_bytes
from flatcloud.proto.session import Closed, ViewerSession, Violation

log = logging.getLogger("flatcloud.client")

OPEN_TIMEOUT_S = 10.0
BACKOFF_FIRST_S, BACKOFF_MAX_S = 0.1, 1.0


def max_frame_for(layout) -> int:
    """Largest frame a server may send for ``layout`` (the protocol's one formula, in proto/limits.py)."""
    return limits.max_frame_bytes(atlas_bytes(layout))


@dataclass(frozen=True)
class Update:
    """One applied frame, as a headless viewer reports it."""

    tick: int
    kind: str              # "keyframe" or "delta"
    wire_bytes: int        # size of the frame received
    raw_bytes: int         # size of the atlas it brings up to date
    latency_s: float       # server wall clock at the tick to applied here (same-host clocks)
    hash_ok: bool
    tiles: tuple[int, ...]
    codec: str = "atlas"   # "atlas" or "cells"

    @property
    def ratio(self) -> float:
        return self.raw_bytes / max(1, self.wire_bytes)


class ServerRefused(Refused):
    """The server answered with an Error the viewer cannot fix by reconnecting (token, version, full)."""

    def __init__(self, code: messages.ErrorCode, message: str) -> None:
        super().__init__(f"server refused: {code.name}: {message}")
        self.code = code


FATAL = {messages.ErrorCode.UNAUTHORIZED, messages.ErrorCode.UNSUPPORTED_VERSION}

#: What a viewer offers unless told otherwise: both codecs, the cell codec preferred.
DEFAULT_CODECS = (messages.Codec.CELLS, messages.Codec.ATLAS)
#: ``--codec`` names.
CODEC_NAMES = {"atlas": (messages.Codec.ATLAS,), "cells": (messages.Codec.CELLS,), "auto": DEFAULT_CODECS}


class StreamViewer:
    """``url`` is one server address or several (an origin and its relays, a list or comma-separated): a lost
    connection fails over to the next at once; only after a whole round of failures does it back off."""

    def __init__(self, url: str | Sequence[str], name: str = "viewer", token: str = "", reconnect: bool = True,
                 codecs: tuple[messages.Codec, ...] = DEFAULT_CODECS, tap: Callable[[bytes, int], None] | None = None) -> None:
        self.urls = [u.strip() for u in url.split(",") if u.strip()] if isinstance(url, str) else list(url)   # "ws://a,ws://b" too
        if not self.urls:
            raise ValueError("StreamViewer needs at least one server URL")
        self.url, self.name, self.token, self.reconnect = self.urls[0], name, token, reconnect
        self.codecs = tuple(codecs)
        self._at = 0                     # index of self.url in self.urls
        self.welcome: messages.Welcome | None = None
        self.replica: AtlasReplica | CellReplica | None = None
        self.scene: messages.SceneSummary | None = None
        self.resyncs = 0
        self.reconnects = 0
        #: called with every binary message the server sends and its arrival (ns), before it is read (a recorder)
        self.tap = tap
        self._session: ViewerSession | None = None

    async def updates(self) -> AsyncIterator[Update]:
        backoff = BACKOFF_FIRST_S
        failed = 0                       # connections in a row that ended without a frame
        while True:
            got = False
            try:
                async for update in self._one_connection():
                    backoff, got = BACKOFF_FIRST_S, True
                    yield update
                if not self.reconnect:
                    return
            except ServerRefused:
                raise
            except (OSError, websockets.InvalidHandshake, websockets.ConnectionClosed, TimeoutError) as exc:
                if not self.reconnect:
                    raise
                log.info("%s: connection to %s lost (%s)", self.name, self.url, exc)
            failed = 0 if got else failed + 1
            if len(self.urls) > 1:       # fail over: the next address at once, backing off only after a whole round
                self._at = (self._at + 1) % len(self.urls)
                self.url = self.urls[self._at]
                if got or failed % len(self.urls):
                    self.reconnects += 1
                    continue
            log.info("%s: retrying %s in %.1f s", self.name, self.url, backoff)
            await asyncio.sleep(backoff)
            backoff = min(BACKOFF_MAX_S, backoff * 2)
            self.reconnects += 1

    async def _one_connection(self) -> AsyncIterator[Update]:
        session = self._session = ViewerSession(self.token, self.name, codecs=self.codecs)
        # The Welcome and the first keyframe can arrive in one read, before the
        # limit can be tightened, so the connection starts at the protocol-wide
        # bound and narrows to this atlas's worst-case keyframe once welcomed.
        async with connect(self.url, compression=None, max_size=limits.MAX_FRAME_BYTES, open_timeout=OPEN_TIMEOUT_S,
                           ping_interval=limits.PING_INTERVAL_S, ping_timeout=limits.PING_TIMEOUT_S) as ws:
            for hello in session.data_to_send():
                await ws.send(hello)
            async for data in ws:
                if isinstance(data, str):
                    session.close_with(messages.ErrorCode.BAD_FRAME, "text messages are not part of the protocol")
                    events = []
                else:
                    if self.tap is not None:
                        self.tap(data, time.time_ns())
                    events = session.receive(data)
                received_at = time.time()
                for event in events:
                    if isinstance(event, messages.Welcome):
                        self._welcomed(event, ws, session)
                    elif isinstance(event, messages.SceneUpdate):
                        self.scene = event.scene
                        if isinstance(self.replica, CellReplica):
                            try:
                                self.replica.scene_update(event.tick, event.scene)
                            except messages.ProtocolError as exc:
                                session.close_with(exc.code, exc.message)
                    elif isinstance(event, messages.FRAME_MESSAGES):
                        update = self._apply(event, len(data), received_at, session)
                        if update is not None:
                            yield update
                    elif isinstance(event, Closed):
                        if event.code in FATAL:
                            raise ServerRefused(event.code, event.message)
                        log.info("%s: server closed the stream: %s %s", self.name, event.code.name, event.message)
                    elif isinstance(event, Violation):
                        log.warning("%s: protocol violation by the server: %s", self.name, event.message)
                for out in session.data_to_send():
                    await ws.send(out)
                if session.closed:
                    await ws.close()
                    return

    def request_keyframe(self, reason: str) -> None:
        """Ask the server for a keyframe of the newest tick (sent with the next message out; the budget is one a second)."""
        if self._session is not None and not self._session.closed:
            self._session.request_keyframe(reason)

    @property
    def codec(self) -> str:
        """The codec of the current connection: "cells" or "atlas"."""
        return "cells" if isinstance(self.replica, CellReplica) else "atlas"

    def _welcomed(self, welcome: messages.Welcome, ws, session: ViewerSession) -> None:
        layout = welcome.scene.layout
        if welcome.codec is messages.Codec.CELLS:
            self.replica = CellReplica(layout, welcome.scene)     # a new connection: a new weather timeline
        elif self.replica is None or self.replica.layout != layout or isinstance(self.replica, CellReplica):
            self.replica = AtlasReplica(layout)
        else:
            self.replica.valid = False          # a new connection: wait for its keyframe
        if self.welcome is not None and self.welcome.epoch != welcome.epoch:
            log.info("%s: server restarted (epoch %d -> %d)", self.name, self.welcome.epoch, welcome.epoch)
        self.welcome, self.scene = welcome, welcome.scene
        limit = max_frame_for(layout)
        if welcome.codec is messages.Codec.CELLS:     # 64 steps or the largest window may outgrow an atlas keyframe
            limit = max(limit, cell_max_frame((layout.nz, layout.ny, layout.nx)))
        ws.protocol.max_message_size = session.max_frame = limit

    def _apply(self, frame, wire_bytes: int, received_at: float, session: ViewerSession) -> Update | None:
        replica = self.replica
        assert replica is not None, "frames come only once welcomed, and the Welcome sets the replica"
        try:
            applied = replica.apply(frame)
        except (messages.ProtocolError, ValueError) as exc:
            log.warning("%s: cannot apply %s for tick %d (%s); asking for a keyframe", self.name, type(frame).__name__, frame.tick, exc)
            replica.valid = False
            self.resyncs += 1
            session.request_keyframe(str(exc)[:200])
            return None
        if not applied.hash_ok:
            log.warning("%s: hash mismatch at tick %d; asking for a keyframe", self.name, frame.tick)
            self.resyncs += 1
            session.request_keyframe("hash mismatch")
        latency = received_at - frame.sent_at_us * 1e-6 if frame.sent_at_us else float("nan")
        return Update(applied.tick, applied.kind, wire_bytes, replica.raw_bytes, latency, applied.hash_ok, applied.tiles, self.codec)
