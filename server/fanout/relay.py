"""A relay: serves viewers the origin's stream, read from NATS JetStream, without decoding a frame's payload.

This is the relay's I/O shell: the NATS subscription, the reads of JetStream's last values, and the WebSocket
server.  What a message means and which frame a viewer gets next are decided by the pure core
(:mod:`flatcloud.server.fanout.relay_core`, whose docstring is the theory of operation); this module carries out
its :class:`~flatcloud.server.fanout.relay_core.Effects`.  The endpoints and the entry point are in
:mod:`flatcloud.server.fanout.relay_ops`.

Viewers speak the same WebSocket protocol as with the daemon: the handshake, token checks, budgets, the codec pick
and the receive loop are the daemon's (:class:`~flatcloud.server.serve.connection.ViewerConnection`); only the
sender differs.  Its mailbox is still latest-only (a wake flag and a baseline): it forwards the bytes the origin
encoded, as :meth:`~flatcloud.server.fanout.ring.CodecRing.next_send` says.
"""

from __future__ import annotations

import asyncio
import logging
from collections import OrderedDict
from typing import Any

import websockets
from websockets.asyncio.server import ServerConnection

from flatcloud.core.errors import Unreachable
from flatcloud.proto import messages
from flatcloud.proto.limits import MAX_PER_IP, MAX_VIEWERS
from flatcloud.server.fanout.nats_stream import CODEC_TOKENS, H_EPOCH, H_TICK, NatsOptions, connect, stream_name, subject
from flatcloud.server.fanout.relay_core import Effects, RelayCore, Scenes
from flatcloud.server.fanout.ring import ATLAS, CODECS, RING_TICKS, CodecRing, Frame, RelayStats
from flatcloud.server.serve.access import Tokens
from flatcloud.server.serve.connection import Viewer, ViewerConnection, close_viewers, listen, peer_address, serve_counted
from flatcloud.server.serve.stats import ServiceStats

log = logging.getLogger("flatcloud.relay")

SUB_PENDING_BYTES = 256 << 20   # bytes nats-py holds for the subscription before it drops messages (a slow consumer)


class RelayService:
    """Serve viewers at ``ws://host:port`` the weather ``weather`` that the origin publishes on NATS."""

    def __init__(self, nats: NatsOptions | None, weather: str = "default", host: str = "127.0.0.1", port: int = 8765, *,
                 tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS, max_per_ip: int = MAX_PER_IP, ssl=None,
                 ring_ticks: int = RING_TICKS, pending_msgs_limit: int | None = None,
                 pending_bytes_limit: int = SUB_PENDING_BYTES, verifier=None) -> None:
        self.nats, self.weather = nats, weather
        #: the frame table and every decision about a message (a server/fanout/signing.py Verifier: only the origin's)
        self.core = RelayCore(weather, ring_ticks, verifier)
        self.verifier = verifier
        self.host, self.port, self.ssl = host, port, ssl
        self.tokens, self.max_viewers, self.max_per_ip = tokens, max_viewers, max_per_ip
        #: nats-py's limits on the subscription's queue (messages past them are dropped: a slow-consumer report)
        self.pending = {"pending_bytes_limit": pending_bytes_limit,
                        **({"pending_msgs_limit": pending_msgs_limit} if pending_msgs_limit is not None else {})}
        self.viewers: set[Viewer] = set()
        self.stats = ServiceStats()            # what ViewerConnection counts (connects, refusals, resyncs, traffic)
        self.per_ip: dict[str, int] = {}
        self.failure: str | None = None
        self.nats_connected = False
        self._nc: Any = None
        self._js: Any = None
        self._server: Any = None
        self._recovering: asyncio.Task | None = None
        self._recover_again = False             # a gap came while a recovery was under way: read once more after it
        self._buffer: list | None = None        # live messages held while a recovery reads the stream
        self.finished = asyncio.Event()

    # -- the core's view, as the connections and endpoints ask it ---------------------------
    @property
    def relay_stats(self) -> RelayStats:
        return self.core.stats

    @property
    def rings(self) -> dict[messages.Codec, CodecRing]:
        return self.core.rings

    @property
    def epoch(self) -> int | None:
        return self.core.epoch

    @property
    def ready(self) -> bool:
        return self.core.ready

    @property
    def codecs(self) -> tuple[messages.Codec, ...]:
        return self.core.codecs

    @property
    def scene(self) -> messages.SceneSummary | None:
        return self.core.scene

    @property
    def newest(self) -> int | None:
        return self.core.newest

    @property
    def deltas(self) -> OrderedDict[int, Frame]:
        return self.core.deltas

    def summary(self, scene: Scenes | None = None, cells: bool = False) -> messages.SceneSummary:
        return self.core.summary(scene, cells)

    def newest_for(self, codec: messages.Codec) -> int | None:
        return self.core.newest_for(codec)

    def scene_at(self, tick: int | None) -> tuple[int, Scenes]:
        return self.core.scene_at(tick)

    cell_viewers = 0                       # counted by the connections; a relay encodes nothing for them
    drain_deadline: float | None = None    # close_viewers' own bound applies at a relay's stop

    @property
    def url(self) -> str:
        return f"{'wss' if self.ssl else 'ws'}://{self.host}:{self.port}"

    # -- life cycle ------------------------------------------------------------------------
    async def start(self) -> None:
        from nats.errors import Error as NatsError

        assert self.nats is not None, "a relay reads NATS (a replay, server/replay/service.py, has no NATS)"

        async def disconnected() -> None:
            self.nats_connected = False
            self.core.disconnected()
            log.warning("NATS: relay disconnected; viewers keep their frames and wait")

        async def reconnected() -> None:
            self.nats_connected = True
            log.info("NATS: relay reconnected; reading the stream's last values")
            self._recover()

        try:
            self._nc = await connect(self.nats, f"flatcloud-relay-{self.weather}", disconnected_cb=disconnected,
                                     reconnected_cb=reconnected, error_hook=self._nats_error)
        except (OSError, NatsError, asyncio.TimeoutError) as exc:
            raise Unreachable(f"cannot reach NATS at {','.join(self.nats.servers)}: {exc or type(exc).__name__}") from None
        self.nats_connected = True
        self._js = self._nc.jetstream(timeout=2.0)
        await self._nc.subscribe(subject(self.weather, ">"), cb=self._on_msg, **self.pending)
        self._recover()
        self._server = await listen(self._handler, self.host, self.port, self.ssl)
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("relaying weather %r from NATS %s on %s", self.weather, ",".join(self.nats.servers), self.url)
        if self.verifier is None:
            log.warning("no --nats-verify-key: this relay serves whatever anyone who may publish on %s sends (server/fanout/signing.py)",
                        subject(self.weather, ">"))

    async def stop(self) -> None:
        await close_viewers(self.viewers, self._server, "relay is shutting down")
        self._server = None
        if self._recovering is not None:
            self._recovering.cancel()
            await asyncio.gather(self._recovering, return_exceptions=True)
        if self._nc is not None:
            try:
                await self._nc.close()
            except Exception:                  # the NATS server may be gone already
                pass
            self._nc = None
        self.finished.set()

    async def __aenter__(self) -> "RelayService":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    # -- the stream ------------------------------------------------------------------------
    async def _on_msg(self, msg) -> None:
        if self._buffer is not None:
            self._buffer.append((msg.subject, msg.headers or {}, msg.data))
            return
        self.deliver(msg.subject, msg.headers or {}, msg.data)

    def deliver(self, subj: str, headers: dict, data: bytes, live: bool = True) -> None:
        """One NATS message (``live``, or read back from JetStream): the core takes it, this shell does what it says."""
        self._apply(self.core.take(subj, headers, data, live))

    def _apply(self, effects: Effects) -> None:
        if effects.restarted is not None:
            for v in list(self.viewers):
                v.session.close_with(messages.ErrorCode.SHUTTING_DOWN, "the origin restarted (new epoch); reconnect")
        if effects.ticked:
            self.stats.record_tick(0.0)
        if effects.wake:
            for v in self.viewers:
                v.wake.set()
        if effects.read is not None:
            self._recover(again=effects.read)

    def _nats_error(self, exc: Exception) -> None:
        """nats-py dropped messages of ours (a slow consumer): treat it as a gap in every codec."""
        from nats.errors import SlowConsumerError

        if isinstance(exc, SlowConsumerError):
            self._apply(self.core.slow_consumer())

    def _recover(self, again: bool = False) -> None:
        """Read the stream's last values (meta, keyframe, the deltas after it); if one read is under way, none, or with
        ``again`` one more after it (what it reads may predate the gap that asks)."""
        if self._recovering is None or self._recovering.done():
            self._recovering = asyncio.get_running_loop().create_task(self._read_last_values(), name="flatcloud-relay-recover")
        elif again:
            self._recover_again = True

    async def _read_last_values(self) -> None:
        from nats.errors import Error as NatsError
        from nats.js.errors import NotFoundError

        self.relay_stats.recoveries += 1
        self._buffer = []
        stream = stream_name(self.weather)
        try:
            got = []
            try:
                meta = await self._js.get_last_msg(stream, subject(self.weather, "meta"))
            except NotFoundError:
                meta = None
            if meta is not None:
                got.append(meta)
                epoch = str((meta.headers or {}).get(H_EPOCH))
                for codec in CODECS:
                    try:
                        token = CODEC_TOKENS[codec]
                        if codec != ATLAS:
                            got.append(await self._js.get_last_msg(stream, subject(self.weather, token, "meta")))
                        key = await self._js.get_last_msg(stream, subject(self.weather, token, "key"))
                        got.append(key)
                        if epoch == str((key.headers or {}).get(H_EPOCH)):
                            t = int(key.headers[H_TICK])
                            while True:
                                t += 1
                                got.append(await self._js.get_last_msg(stream, subject(self.weather, token, "delta", t)))
                    except NotFoundError:
                        pass
            for msg in got:
                self.deliver(msg.subject, msg.headers or {}, msg.data, live=False)
        except (NatsError, OSError, asyncio.TimeoutError) as exc:
            log.warning("could not read the stream's last values (%s: %s); live frames only", type(exc).__name__, exc)
        finally:
            held, self._buffer = self._buffer or [], None
            for subj, headers, data in held:
                self.deliver(subj, headers, data)
            for v in self.viewers:
                v.wake.set()
        if self._recover_again:
            self._recover_again = False
            self._recovering = asyncio.get_running_loop().create_task(self._read_last_values(), name="flatcloud-relay-recover")

    # -- viewers ---------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        await serve_counted(RelayConnection(self, ws, peer_address(ws)))

    @property
    def handler(self):
        """The WebSocket handler (for a server the caller runs, as the tests do without NATS)."""
        return self._handler


class RelayConnection(ViewerConnection):
    """The daemon's viewer connection, with a sender that forwards the origin's frames."""

    def __init__(self, relay: RelayService, ws: ServerConnection, ip: str) -> None:
        super().__init__(relay, ws, ip)
        self.relay = relay

    async def serve(self) -> None:
        if not self.relay.ready:             # nothing (or only a meta) from the origin yet: the viewer retries (or fails over)
            await self._refuse(messages.ErrorCode.SHUTTING_DOWN, "the relay has no stream from the origin yet; try again")
            return
        await super().serve()

    async def _send_loop(self) -> None:
        viewer = self.viewer
        assert viewer is not None                  # the sender starts once the viewer is welcomed
        session = viewer.session
        ring = self.relay.core.ring_for(viewer.codec)
        try:
            while await self._woken():
                while not session.closed:
                    step = ring.next_send(viewer.baseline, viewer.scene_tick)
                    if step is None:
                        break
                    if step.frame is None:                     # a weather it may have missed: a keyframe instead
                        viewer.baseline = None
                        continue
                    for entry in step.scenes:
                        session.send_encoded(entry.data)
                        viewer.scene_tick = entry.tick
                    f = step.frame
                    if f.base_tick is None:
                        viewer.keyframes_sent += 1
                        if viewer.baseline is not None:
                            viewer.skipped += max(0, f.tick - viewer.baseline - 1)
                    await self._deliver(f.data, f.tick)
        except websockets.ConnectionClosed:
            pass

    def _weather_change(self, req: messages.WeatherChange) -> messages.ChangeResult:
        self.relay.stats.reject("change_at_relay")
        name = self.viewer.name if self.viewer is not None else "?"
        self.logs.info("change refused", "weather change %d from %r refused: sent to a relay", req.request_id, name)
        return messages.ChangeResult(req.request_id, False, "this is a relay: send weather changes to the origin server (flatcloud control ORIGIN_URL)")
