"""One viewer's connection: the protocol spoken over one WebSocket.

Theory of operation
-------------------
The service makes one :class:`ViewerConnection` per accepted WebSocket and
awaits :meth:`~ViewerConnection.serve`.  The connection reads the Hello
(within ``HANDSHAKE_TIMEOUT_S``), refuses it or answers Welcome, then runs
two tasks until either side closes:

* the *receive loop* feeds every message to the sans-I/O
  :class:`~flatcloud.proto.session.ServerSession` and acts on its events:
  a KeyframeRequest drops the viewer's baseline, a WeatherChange is checked
  against the admin tokens and applied through the service
  (``changes.py``), a violation or an Error ends the connection;
* the *sender task* owns all writes to the socket.  Its viewer has a
  *latest-only mailbox*: the tick loop only sets :attr:`Viewer.wake`; the
  sender wakes, asks the encoder for the frame from the viewer's baseline to
  the newest tick (from the encoder of the viewer's codec: the atlas
  :class:`~flatcloud.server.encode.encoder.DeltaEncoder` or the
  :class:`~flatcloud.server.encode.cell_encoder.CellEncoder`), sends first the
  SceneUpdates of every weather change up to that tick it has not been told
  (so a cell-codec viewer always knows the wind of each step before the
  step), then the frame, and moves the baseline.  Ticks that passed while
  a send was blocked are skipped, never queued, so a slow or stalled viewer
  costs the tick loop nothing and holds at most one frame (plus the socket's
  write buffer) on the server.

Whatever one connection may spend (messages, bytes, log lines) is decided
here, per connection; the service only counts.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import websockets
from websockets.asyncio.server import ServerConnection, serve

import flatcloud
from flatcloud.proto import messages
from flatcloud.proto.limits import (
    CHANGE_BURST, CHANGES_PER_S, CLOSE_TIMEOUT_S, MAX_CLIENT_FRAME_BYTES, PING_INTERVAL_S, PING_TIMEOUT_S, WRITE_LIMIT_BYTES,
    HANDSHAKE_TIMEOUT_S, KEYFRAME_REQUEST_BURST, KEYFRAME_REQUESTS_PER_S, LOG_LINES_PER_WINDOW,
    LOG_WINDOW_S, SHUTDOWN_DRAIN_S, VIEWER_BYTE_BURST, VIEWER_BYTES_PER_S, VIEWER_MESSAGE_BURST, VIEWER_MESSAGES_PER_S,
)
from flatcloud.proto.session import Closed, ServerSession, Violation, pick_codec
from flatcloud.server.serve.access import Tokens
from flatcloud.server.serve.budget import LogBudget, TokenBucket, printable
from flatcloud.server.serve.page import PageServer
from flatcloud.server.serve.stats import ServiceStats

log = logging.getLogger("flatcloud.server")

# WebSocket close codes for refusals (RFC 6455 §7.4.1); anything else is a protocol error (1002).
# 1013: try again later (full, or a relay without the origin's stream yet)
_CLOSE_CODES = {messages.ErrorCode.UNAUTHORIZED: 1008, messages.ErrorCode.SERVER_FULL: 1013, messages.ErrorCode.SHUTTING_DOWN: 1013}


@dataclass(eq=False)
class Viewer:
    """A welcomed viewer, as the service sees it: its session, its mailbox and what it was sent."""

    name: str
    peer: str
    session: ServerSession
    ws: ServerConnection | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    baseline: int | None = None
    codec: messages.Codec = messages.Codec.ATLAS
    scene_tick: int = 0             # first tick of the newest weather this viewer was told of
    frames_sent: int = 0
    keyframes_sent: int = 0
    bytes_sent: int = 0
    skipped: int = 0


class FrameSource(Protocol):
    """What a viewer's connection asks of the server behind it: the daemon's WeatherService, or a RelayService.

    ``scene`` values are the source's own (a Scene, a relay's published Scenes): a connection only hands them back.
    """

    stats: ServiceStats
    viewers: set[Viewer]
    per_ip: dict[str, int]              # open connections per address (the source counts them around serve())
    tokens: Tokens | None
    max_viewers: int
    max_per_ip: int
    cell_viewers: int
    drain_deadline: float | None

    @property
    def epoch(self) -> int | None: ...

    @property
    def codecs(self) -> tuple[messages.Codec, ...]: ...

    def summary(self, scene: Any = None, cells: bool = False) -> messages.SceneSummary: ...

    def scene_at(self, tick: int | None) -> tuple[int, Any]: ...

    def newest_for(self, codec: messages.Codec) -> int | None: ...


class BudgetedConnection(ServerConnection):
    """A server WebSocket that counts every byte its peer sends, control frames included, against a budget.

    WebSocket pings are answered inside the WebSocket layer, below any message
    handler, so only the transport sees all that a peer sends.  Over the budget
    the connection stops reading, drops what still comes, and calls
    :attr:`on_over_budget` (the viewer's connection then says why and closes;
    it checks :attr:`over_budget` itself when the Hello came in the same breath).
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.byte_budget = TokenBucket(VIEWER_BYTES_PER_S, VIEWER_BYTE_BURST)
        self.over_budget: str | None = None
        self.on_over_budget: Callable[[str], None] | None = None

    def data_received(self, data: bytes) -> None:
        if self.over_budget is not None:
            return                                  # past the budget nothing is parsed (the connection is closing)
        super().data_received(data)                 # at most one read past the budget
        if not self.byte_budget.take(len(data)):
            self.over_budget = f"more than {VIEWER_BYTES_PER_S} bytes per second"
            self.transport.pause_reading()
            if self.on_over_budget is not None:
                self.on_over_budget(self.over_budget)


class ViewerConnection:
    """Serve one WebSocket ``ws`` from ``ip`` for ``service``: handshake, receive loop, sender task.

    A source's connection subclasses this with its sender (:meth:`_send_loop`) and its answer to a WeatherChange
    (:meth:`_weather_change`): the daemon's in :mod:`flatcloud.server.serve.weather_connection`, a relay's in
    :mod:`flatcloud.server.fanout.relay`.
    """

    def __init__(self, service: FrameSource, ws: ServerConnection, ip: str) -> None:
        self.service = service
        self.ws = ws
        self.ip = ip
        self.peer = "%s:%s" % ws.remote_address[:2] if ws.remote_address else "?"
        self.session = ServerSession()
        self.viewer: Viewer | None = None
        # What this connection may cost; over any of them it is told why and closed.
        self.message_budget = TokenBucket(VIEWER_MESSAGES_PER_S, VIEWER_MESSAGE_BURST)   # bytes: BudgetedConnection
        self.keyframe_budget = TokenBucket(KEYFRAME_REQUESTS_PER_S, KEYFRAME_REQUEST_BURST)
        self.change_budget = TokenBucket(CHANGES_PER_S, CHANGE_BURST)
        self.logs = LogBudget(log, LOG_LINES_PER_WINDOW, LOG_WINDOW_S)
        self.closed_because: str | None = None      # set when this side ends the connection for a budget

    def _over_budget(self, data: bytes | str) -> str | None:
        """Why one more message ``data`` is over this connection's budget, or None."""
        if not self.message_budget.take():
            return f"more than {VIEWER_MESSAGES_PER_S:g} messages per second"
        return None

    def _close_over_budget(self, why: str) -> None:
        """Tell the viewer why and close (its sender task sends the Error frame, then closes)."""
        if not self.session.closed:
            self.session.close_with(messages.ErrorCode.RATE_LIMITED, f"over budget: {why}")
            self.service.stats.reject("rate_limited")
            self.closed_because = f"over budget: {why}"
        if self.viewer is not None:
            self.viewer.wake.set()

    async def serve(self) -> None:
        """Run the connection until it closes; the viewer is in ``service.viewers`` while it is welcomed."""
        svc, ws, session, peer, ip = self.service, self.ws, self.session, self.peer, self.ip
        if svc.per_ip[ip] > svc.max_per_ip:
            await self._refuse(messages.ErrorCode.SERVER_FULL, f"too many connections from {ip} (limit {svc.max_per_ip})")
            return
        try:
            first = await asyncio.wait_for(ws.recv(), HANDSHAKE_TIMEOUT_S)
        except (TimeoutError, asyncio.TimeoutError):
            await self._refuse(messages.ErrorCode.BAD_FRAME, f"no hello within {HANDSHAKE_TIMEOUT_S:g} s")
            return
        except websockets.ConnectionClosed:
            return
        events = _feed(session, first)
        hello = events[0] if events and isinstance(events[0], messages.Hello) else None
        if hello is None:
            why = events[0].message if events and isinstance(events[0], (Violation, Closed)) else "expected a hello"
            await self._refuse(None, why)
            return
        if svc.tokens is not None and not svc.tokens.may_view(hello.token):
            await self._refuse(messages.ErrorCode.UNAUTHORIZED, "wrong or missing token")
            return
        if len(svc.viewers) >= svc.max_viewers:
            await self._refuse(messages.ErrorCode.SERVER_FULL, f"server is full ({svc.max_viewers} viewers)")
            return
        codec = pick_codec(hello.codecs, svc.codecs)
        if codec is not messages.Codec.UNSPECIFIED and codec not in svc.codecs:
            await self._refuse(messages.ErrorCode.UNSUPPORTED_VERSION, f"no common codec: the viewer accepts "
                               f"{', '.join(c.name for c in hello.codecs)}, this server offers {', '.join(c.name for c in svc.codecs)}")
            return
        cells = codec is messages.Codec.CELLS
        scene_tick, scene = svc.scene_at(svc.newest_for(messages.Codec.CELLS if cells else messages.Codec.ATLAS))
        epoch = svc.epoch
        assert epoch is not None, "a source welcomes viewers once it has an epoch"
        session.accept(messages.Welcome(svc.summary(scene, cells), epoch, f"flatcloud {flatcloud.__version__}", messages.PROTOCOL_VERSION, codec))
        viewer = self.viewer = Viewer(hello.viewer_name or "anonymous", peer, session, ws, codec=messages.Codec.ATLAS if not cells else codec,
                                      scene_tick=scene_tick)
        svc.viewers.add(viewer)
        svc.cell_viewers += cells
        svc.stats.connects += 1
        log.info("viewer %r connected from %s (%d viewers)", viewer.name, peer, len(svc.viewers))
        await self._welcomed(viewer)
        viewer.wake.set()
        sender = asyncio.create_task(self._send_loop(), name=f"flatcloud-send-{viewer.name}")
        reason = "connection closed by the viewer"
        if isinstance(ws, BudgetedConnection):
            ws.on_over_budget = self._close_over_budget
            if ws.over_budget is not None:          # the flood came with the Hello
                self._close_over_budget(ws.over_budget)
        try:
            async for data in ws:
                over = self._over_budget(data)
                for event in () if over else _feed(session, data):
                    if isinstance(event, messages.KeyframeRequest):
                        if not self.keyframe_budget.take():
                            over = f"more than {KEYFRAME_REQUESTS_PER_S:g} keyframe requests per second"
                            break
                        self.logs.info("keyframe", "viewer %r asked for a keyframe (%s)", viewer.name, printable(event.reason))
                        viewer.baseline = None
                        svc.stats.resyncs += 1
                    elif isinstance(event, messages.WeatherChange):
                        if not self.change_budget.take():
                            over = f"more than {CHANGES_PER_S:g} weather changes per second"
                            break
                        session.send(self._weather_change(event))
                    elif isinstance(event, messages.ReplayControl):
                        if not self.change_budget.take():     # one budget for an admin's requests
                            over = f"more than {CHANGES_PER_S:g} weather changes per second"
                            break
                        session.send(self._replay_control(event))
                    elif isinstance(event, Violation):
                        reason = f"protocol violation: {event.message}"
                    elif isinstance(event, Closed):
                        reason = f"viewer sent error {event.code.name}: {printable(event.message)}"
                if over:
                    self._close_over_budget(over)
                viewer.wake.set()
                if session.closed:
                    break
        except websockets.ConnectionClosed as exc:
            reason = f"connection lost ({exc.rcvd.reason if exc.rcvd and exc.rcvd.reason else 'no close frame'})"
        finally:
            if session.closed and not sender.done():      # its last frames and the Error go out first, within the bound
                deadline = svc.drain_deadline or time.monotonic() + SHUTDOWN_DRAIN_S
                try:
                    await asyncio.wait_for(asyncio.shield(sender), max(0.0, deadline - time.monotonic()))
                except (TimeoutError, asyncio.TimeoutError):
                    pass
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
            svc.viewers.discard(viewer)
            svc.cell_viewers -= cells
            svc.stats.bytes_sent += viewer.bytes_sent
            svc.stats.skipped += viewer.skipped
            svc.stats.keyframes += viewer.keyframes_sent
            self.logs.flush()
            reason = self.closed_because or reason
            log.info("viewer %r from %s closed: %s (sent %d frames, %d keyframes, skipped %d)", viewer.name, peer, reason,
                     viewer.frames_sent, viewer.keyframes_sent, viewer.skipped)

    async def _refuse(self, code: messages.ErrorCode | None, why: str) -> None:
        """Say why (an Error frame when ``code`` is given), count the refusal and close."""
        ws, session = self.ws, self.session
        if code is not None:
            session.reject(code, why)
        self.service.stats.reject(code.name.lower() if code is not None else "protocol")
        log.info("refused %s: %s", self.peer, why)
        try:
            for data in session.data_to_send():
                await ws.send(data)
            await ws.close(_CLOSE_CODES.get(code, 1002) if code is not None else 1002, why[:120])
        except websockets.ConnectionClosed:
            pass

    async def _welcomed(self, viewer: Viewer) -> None:
        """The viewer was just welcomed (before its sender starts): a source's hook."""

    async def _send_loop(self) -> None:
        """The sender task: the only writer to the socket once the viewer is welcomed (the source's own)."""
        raise NotImplementedError

    async def _woken(self) -> bool:
        """Wait for the mailbox, then send what the session queued; False (the socket closed) once the session is."""
        assert self.viewer is not None
        await self.viewer.wake.wait()
        self.viewer.wake.clear()
        for data in self.session.data_to_send():
            await self.ws.send(data)
        if self.session.closed:
            await self.ws.close()
            return False
        return True

    async def _deliver(self, data: bytes, tick: int) -> None:
        """Send one encoded frame (and whatever the session queued before it); the viewer's baseline is then ``tick``."""
        viewer = self.viewer
        assert viewer is not None
        self.session.send_encoded(data)
        for out in self.session.data_to_send():
            await self.ws.send(out)
        viewer.baseline = tick
        viewer.frames_sent += 1
        viewer.bytes_sent += len(data)

    def _weather_change(self, req: messages.WeatherChange) -> messages.ChangeResult:
        """The answer to a WeatherChange (the source's own)."""
        raise NotImplementedError

    def _replay_control(self, req: messages.ReplayControl) -> messages.ChangeResult:
        """The answer to a ReplayControl: refused, but by a replay (server/replay/service.py)."""
        self.service.stats.reject("replay_control_not_a_replay")
        return messages.ChangeResult(req.request_id, False, "this server does not replay a recording: pause, resume and seek go to "
                                                            "flatcloud replay")


async def listen(handler, host: str, port: int, ssl=None, page_stats: ServiceStats | None = None):
    """The WebSocket server of a source's viewers (the daemon's, a relay's, a replay's): the protocol's frame limit,
    keep-alive and timeouts, the byte budget of every connection (:class:`BudgetedConnection`), and with
    ``page_stats`` the browser page on ``GET /`` (server/serve/page.py)."""
    return await serve(handler, host, port, compression=None, max_size=MAX_CLIENT_FRAME_BYTES, ping_interval=PING_INTERVAL_S,
                       ping_timeout=PING_TIMEOUT_S, write_limit=WRITE_LIMIT_BYTES, open_timeout=HANDSHAKE_TIMEOUT_S,
                       close_timeout=CLOSE_TIMEOUT_S, ssl=ssl, create_connection=BudgetedConnection,
                       process_request=PageServer(stats=page_stats) if page_stats is not None else None)


async def serve_counted(connection: ViewerConnection) -> None:
    """Serve ``connection`` to its end, counted against its address in its source's ``per_ip`` while it is open."""
    per_ip, ip = connection.service.per_ip, connection.ip
    per_ip[ip] = per_ip.get(ip, 0) + 1
    try:
        await connection.serve()
    finally:
        per_ip[ip] -= 1
        if not per_ip[ip]:
            del per_ip[ip]


def peer_address(ws: ServerConnection) -> str:
    return ws.remote_address[0] if ws.remote_address else "?"


def _feed(session: ServerSession, data: bytes | str) -> list:
    if isinstance(data, str):
        return [session.close_with(messages.ErrorCode.BAD_FRAME, "text messages are not part of the protocol; frames are binary")]
    return session.receive(data)


async def close_viewers(viewers: set[Viewer], server, why: str, deadline: float | None = None) -> None:
    """Send every viewer ``Error{SHUTTING_DOWN, why}`` after what it is still owed, wait until each connection has
    closed or ``deadline`` (default: ``SHUTDOWN_DRAIN_S`` from now), cut the ones still open, then close the
    listener ``server`` (None: there is none)."""
    if deadline is None:
        deadline = time.monotonic() + SHUTDOWN_DRAIN_S
    for v in list(viewers):
        v.session.close_with(messages.ErrorCode.SHUTTING_DOWN, why)
        v.wake.set()
    if server is None:
        return
    while viewers and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    for v in list(viewers):
        log.warning("viewer %r from %s did not take its last frames and the shutdown notice within %g s: cut", v.name, v.peer,
                    SHUTDOWN_DRAIN_S)
        if v.ws is not None and v.ws.transport is not None:
            v.ws.transport.abort()
    server.close()
    await server.wait_closed()
