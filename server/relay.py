"""A relay: serves viewers the origin's stream, read from NATS JetStream, without decoding a frame's payload.

Theory of operation
-------------------
The origin (``serve --nats``, :mod:`flatcloud.server.publisher`) publishes
each tick's delta, a keyframe every few ticks and the scene summary, for
each codec it offers (``atlas`` and, for every scene the cell codec serves,
``cells``), to one stream per weather.  A :class:`RelayService` subscribes
to the stream's subjects and keeps, per the origin's epoch and per codec, a
:class:`CodecRing`:

* ``deltas``: the recent deltas, contiguous, the last one at ``newest``
  (each delta's ``Flatcloud-Base`` header is the tick before it);
* ``key``: the newest keyframe, kept only while every delta from it to
  ``newest`` is held, so a joiner can always be brought to ``newest``;
* ``scenes``: the weather timeline, the codec's published SceneUpdates
  (``meta`` for the atlas codec, ``cells.meta`` with the cell settings),
  each in force from its tick.

Frames are paired with their weather explicitly: each carries, in its
``Flatcloud-Weather`` header, the first tick of the weather the origin
encoded it under, and a meta's SceneUpdate tick is that first tick.  A frame
is served only when the codec's timeline has that weather in force at the
frame's tick (:meth:`CodecRing.paired`); until then it waits in the ring
(the relay reads the retained meta once, in case the live one was lost on
the way), and the meta republished with the origin's next keyframe releases
it.  So a meta whose publish failed at the origin never lets a keyframe or
delta go out with the weather before it: viewers wait a tick instead.  A
frame whose weather never comes (the timeline moved on, or started over
after an outage) is never served; the next paired keyframe brings viewers
past it.

A delta that does not chain onto ``newest`` (a frame lost while NATS was
away, messages nats-py dropped for a slow consumer, a relay that started
late) empties that codec's ring, so a viewer is never sent a delta that does
not start at its baseline.  On start, after every NATS reconnect, at such a
gap and when nats-py reports a slow consumer, the relay reads the stream's
last values (meta, and per codec its meta, keyframe and the deltas after it)
from JetStream, so joiners are answered at once and a gap the stream still
holds is filled at once, not at the origin's next keyframe (a hole the
stream lacks too, frames the origin dropped, waits for the keyframe the
origin publishes after it).

Viewers speak the same WebSocket protocol as with the daemon: the handshake,
token checks, budgets, the codec pick (cells when the viewer accepts it and
the origin publishes it) and the receive loop are the daemon's
(:class:`~flatcloud.server.connection.ViewerConnection`); only the sender
differs.  Its mailbox is still latest-only (a wake flag and a baseline): it
sends the deltas from the viewer's baseline to ``newest``, or the keyframe
and the deltas after it when that is fewer frames, forwarding the bytes the
origin encoded, and before each frame the origin's SceneUpdate of every
weather with first tick in (last told, frame's tick] (what a cell viewer
needs to apply each step; proto/README.md "Cell codec stream").

The cell codec asks more of the timeline than the atlas codec: a cell
keyframe is served only at a tick whose weather the relay knows, and never
older than the weather the viewer was already told.  After a NATS outage
the relay cannot know what changed while it was away, so the first meta
afterwards starts the timeline over, and so does a gap (a weather change
may have been lost with its frames): cell viewers whose baseline is older
than that meta get a cell keyframe from its tick on (atlas viewers are held
back only by the pairing above).  The meta is republished with every
keyframe and names the weather's first tick, so the retained keyframe is
normally paired with the meta read back and served at once.  Nothing falls
back to the atlas codec: a cell viewer that cannot be brought forward
exactly waits for a keyframe (at most ``keyframe_every`` ticks).

Only the origin's frames are forwarded.  With the origin's public key
(``verifier``, server/signing.py) a message whose Ed25519 signature fails is
dropped; then every message must carry valid routing headers, a meta must be
a SceneUpdate, and a key or delta must be the frame kind of its codec and
subject with the headers' ticks (:func:`~flatcloud.proto.messages.frame_kind`),
so an ``Error`` or any other message never reaches a viewer.  Each drop is
counted by reason and logged within a :class:`LogBudget`.  Epochs only grow
(the origin's counter), so an authentic message of an older epoch, replayed,
is ignored.

A WeatherChange is refused with a ChangeResult that says to send it to the
origin.  A new epoch (the origin restarted) closes every viewer with
SHUTTING_DOWN; they reconnect and get the new Welcome.  Until the relay has
an epoch's meta and a first frame (``RelayService.ready``) it refuses viewers
with SHUTTING_DOWN and close code 1013, so they retry or fail over: only then
does it know every codec the origin offers.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import websockets
from websockets.asyncio.server import ServerConnection, serve

from flatcloud.errors import CannotListen, Unreachable
from flatcloud.proto import limits
from flatcloud.proto import messages as m
from flatcloud.proto.limits import (
    CLOSE_TIMEOUT_S, HANDSHAKE_TIMEOUT_S, LOG_LINES_PER_WINDOW, LOG_WINDOW_S, MAX_PER_IP, MAX_VIEWERS, PING_INTERVAL_S,
    PING_TIMEOUT_S, WRITE_LIMIT_BYTES,
)
from flatcloud.server.access import Tokens
from flatcloud.server.budget import LogBudget, printable
from flatcloud.server.connection import BudgetedConnection, Viewer, ViewerConnection, close_viewers
from flatcloud.server.daemon import guard_accept_errors, start_ops, until_stopped, write_port_file
from flatcloud.server.ops import OpsServer
from flatcloud.server.publisher import H_BASE, H_EPOCH, H_TICK, H_WEATHER, NatsOptions, connect, stream_name, subject
from flatcloud.server.state import MAX_TICK
from flatcloud.server.stats import ServiceStats

log = logging.getLogger("flatcloud.relay")

RING_TICKS = 256            # deltas held per codec (a viewer further behind gets the keyframe)
ATLAS, CELLS = "atlas", "cells"
CODECS = (ATLAS, CELLS)
#: codec -> (the keyframe's kind, the delta's kind): the only frames a relay forwards (``messages.frame_kind``)
FRAME_KINDS = {ATLAS: ("keyframe", "delta"), CELLS: ("cell_keyframe", "cell_delta")}
SCENE_TIMELINE = 256        # weathers remembered per codec (as the origin's service does)
SUB_PENDING_BYTES = 256 << 20   # bytes nats-py holds for the subscription before it drops messages (a slow consumer)


@dataclass(frozen=True)
class Frame:
    """One frame as published: its tick, its base tick (None: a keyframe), the bytes the origin encoded, and the first
    tick of the weather it was encoded under (its ``Flatcloud-Weather`` header)."""

    tick: int
    base_tick: int | None
    data: bytes
    weather: int


@dataclass(frozen=True)
class SceneEntry:
    """A weather as a codec's viewers are told it: in force from ``tick``; ``data`` the origin's SceneUpdate bytes."""

    tick: int
    summary: m.SceneSummary
    data: bytes


class CodecRing:
    """One codec's frames as published: the deltas, the joinable keyframe, and the weather timeline.

    ``scenes`` holds the weathers published for this codec (its meta subject), oldest first; the
    timeline is known from ``known_from`` on (the first meta this relay read, or the one read back
    after a NATS reconnect: a change during the outage is not known).  With ``strict`` (the cell
    codec, whose viewers must know the weather of every step) a keyframe is served only at a tick
    whose weather is known and that the viewer's told weather covers (``min_key``).
    """

    def __init__(self, codec: str, ring_ticks: int, strict: bool, stats: "RelayStats") -> None:
        self.codec, self.ring_ticks, self.strict, self.relay_stats = codec, ring_ticks, strict, stats
        self.deltas: OrderedDict[int, Frame] = OrderedDict()
        self.key: Frame | None = None
        self.newest: int | None = None
        self.scenes: deque[SceneEntry] = deque(maxlen=SCENE_TIMELINE)
        self.known_from: int | None = None
        self.missed = False                 # NATS was away: the next meta starts the timeline over
        self.broken = False                 # the chain just broke (a gap): the service reads the retained keyframe

    def clear(self) -> None:
        self.deltas.clear()
        self.key = self.newest = None
        self.scenes.clear()
        self.known_from = None
        self.missed = self.broken = False

    # -- the weather timeline ----------------------------------------------------------------
    def take_scene(self, tick: int, summary: m.SceneSummary, data: bytes) -> bool:
        """A published meta; True when it is a new weather.

        The first meta after a NATS outage (``missed``) starts the timeline over at its tick: a change
        published while the relay was away is not known, so nothing older is trusted for the cell codec.
        """
        last = self.scenes[-1] if self.scenes else None
        if self.missed or last is None:
            self.missed = False
            self.scenes.clear()
            self.scenes.append(SceneEntry(tick, summary, data))
            self.known_from = tick
            return last is None or summary != last.summary
        if tick <= last.tick:
            return False                           # republished with a keyframe (same first tick), or older
        # A change whose summary equals the last one still gets its entry: frames name their weather by first tick.
        self.scenes.append(SceneEntry(tick, summary, data))
        return True

    def weather_of(self, tick: int) -> SceneEntry | None:
        """The weather this relay knows to be in force at ``tick`` (None: older than the known timeline)."""
        held = [e for e in self.scenes if e.tick <= tick]
        return held[-1] if held else None

    def paired(self, f: Frame) -> bool:
        """Whether ``f`` may be served: the weather known in force at its tick is the one it was encoded under.

        A frame whose meta was lost or has not come yet (it names a first tick the timeline lacks), or one older than
        a timeline that started over, is held in the ring but not served until (unless) its meta is taken."""
        entry = self.weather_of(f.tick)
        return entry is not None and entry.tick == f.weather

    def scene_at(self, tick: int | None) -> SceneEntry | None:
        """The weather in force at ``tick`` (the newest if None; the oldest held if ``tick`` is older)."""
        if not self.scenes:
            return None
        if tick is None:
            return self.scenes[-1]
        held = [e for e in self.scenes if e.tick <= tick]
        return held[-1] if held else self.scenes[0]

    def updates(self, after: int, upto: int, baseline: int | None) -> tuple[list[SceneEntry], bool]:
        """Weathers with first tick in (after, upto], oldest first, and whether a viewer at ``baseline`` may have
        missed one this relay does not know (it then needs a keyframe)."""
        if baseline is None:
            forgotten = False
        elif self.known_from is None or baseline < self.known_from:
            forgotten = True
        else:
            forgotten = len(self.scenes) == self.scenes.maxlen and self.scenes[0].tick > after
        return [e for e in self.scenes if after < e.tick <= upto], forgotten

    def joinable_key(self, min_key: int | None = None) -> Frame | None:
        key = self.key
        if key is None or not self.paired(key):
            return None                            # its weather is not known (yet)
        if not self.strict:
            return key
        if self.known_from is None or key.tick < self.known_from or (min_key is not None and key.tick < min_key):
            return None                            # its weather is not known (or older than what the viewer was told)
        return key

    def join_tick(self) -> int | None:
        """The tick a joiner will most likely start from (the weather its Welcome describes)."""
        key = self.joinable_key()
        return key.tick if key is not None else self.newest

    # -- frames ------------------------------------------------------------------------------
    def take_frame(self, f: Frame) -> bool:
        """Hold a published frame; True when viewers have something new."""
        st = self.relay_stats
        st.received += 1
        st.received_bytes += len(f.data)
        st.codec_bytes[self.codec] = st.codec_bytes.get(self.codec, 0) + len(f.data)
        st.last_frame_at = time.monotonic()
        if f.base_tick is None:
            if self.newest is None or f.tick > self.newest:
                if self.newest is not None:
                    st.gaps += 1
                self.deltas.clear()
                self.newest = f.tick
                self.key = f
            elif self.key is None or f.tick > self.key.tick:
                if f.tick == self.newest or (f.tick + 1) in self.deltas:
                    self.key = f
            return True
        if self.newest is not None and f.tick <= self.newest:
            return False                            # already held (a recovery read it first)
        if self.newest is None or f.base_tick != self.newest or f.tick != f.base_tick + 1:
            if self.newest is not None:
                st.gaps += 1
                self.broken = True
                log.info("%s delta %d -> %d does not follow tick %d: reading the retained keyframe", self.codec, f.base_tick,
                         f.tick, self.newest)
            self.deltas.clear()
            self.key = self.newest = None
            return False
        self.deltas[f.tick] = f
        self.newest = f.tick
        while len(self.deltas) > self.ring_ticks:
            dropped, _ = self.deltas.popitem(last=False)
            if self.key is not None and self.key.tick < dropped:
                self.key = None                     # no longer joinable: the next keyframe is
        return True

    def next_frame(self, baseline: int | None, min_key: int | None = None) -> Frame | None:
        """The frame to send a viewer at ``baseline`` next (None: nothing it can use yet)."""
        newest, key = self.newest, self.joinable_key(min_key)
        if newest is None or baseline == newest:
            return None
        if baseline is not None and baseline < newest and (baseline + 1) in self.deltas and self.paired(self.deltas[baseline + 1]):
            if key is None or key.tick <= baseline or newest - baseline <= newest - key.tick + 1:
                return self.deltas[baseline + 1]
        if key is not None and (baseline is None or key.tick > baseline):
            return key                              # never back in time: a viewer ahead of the key waits for the chain
        return None


@dataclass(frozen=True)
class Scenes:
    """What ``RelayService.scene_at`` gives a joiner: the weather in force for each codec's viewers."""

    atlas: SceneEntry | None
    cells: SceneEntry | None


@dataclass
class RelayStats:
    received: int = 0
    received_bytes: int = 0
    gaps: int = 0
    epochs: int = 0
    recoveries: int = 0
    stale: int = 0
    dropped: dict = field(default_factory=dict)   # reason -> messages refused (unsigned, forged, wrong kind, no headers)
    slow_consumer: int = 0              # messages nats-py dropped because the relay was behind
    last_frame_at: float = 0.0
    codec_bytes: dict = field(default_factory=dict)     # codec -> frame bytes received


class RelayService:
    """Serve viewers at ``ws://host:port`` the weather ``weather`` that the origin publishes on NATS."""

    def __init__(self, nats: NatsOptions, weather: str = "default", host: str = "127.0.0.1", port: int = 8765, *,
                 tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS, max_per_ip: int = MAX_PER_IP, ssl=None,
                 ring_ticks: int = RING_TICKS, pending_msgs_limit: int | None = None,
                 pending_bytes_limit: int = SUB_PENDING_BYTES, verifier=None) -> None:
        self.nats, self.weather = nats, weather
        self.verifier = verifier               # a server/signing.py Verifier: only the origin's signed messages are taken
        self.logs = LogBudget(log, LOG_LINES_PER_WINDOW, LOG_WINDOW_S, level=logging.WARNING)   # junk from NATS: bounded
        self.host, self.port, self.ssl = host, port, ssl
        self.tokens, self.max_viewers, self.max_per_ip = tokens, max_viewers, max_per_ip
        self.ring_ticks = ring_ticks
        #: nats-py's limits on the subscription's queue (messages past them are dropped: a slow-consumer report)
        self.pending = {"pending_bytes_limit": pending_bytes_limit,
                        **({"pending_msgs_limit": pending_msgs_limit} if pending_msgs_limit is not None else {})}
        self.viewers: set[Viewer] = set()
        self.stats = ServiceStats()            # what ViewerConnection counts (connects, refusals, resyncs, traffic)
        self.relay_stats = RelayStats()
        self._per_ip: dict[str, int] = {}
        self.failure: str | None = None
        self.epoch: int | None = None
        #: codec name -> its frames and weather timeline (the cell codec's once the origin publishes it)
        self.rings: dict[str, CodecRing] = {c: CodecRing(c, ring_ticks, c == CELLS, self.relay_stats) for c in CODECS}
        self.nats_connected = False
        self._nc: Any = None
        self._js: Any = None
        self._server: Any = None
        self._recovering: asyncio.Task | None = None
        self._recover_again = False             # a gap came while a recovery was under way: read once more after it
        self._gap_read: set[str] = set()        # codecs whose gap was answered by a read (again only after a live keyframe)
        self._weather_read: set[tuple[str, int | None, int]] = set()   # (codec, epoch, first tick) metas read for a frame
        self._buffer: list | None = None        # live messages held while a recovery reads the stream
        self._framed = False                    # a frame of this epoch was taken (see ``ready``)
        self.finished = asyncio.Event()

    # -- the atlas codec's ring, as before there were two ----------------------------------
    @property
    def deltas(self) -> OrderedDict[int, Frame]:
        return self.rings[ATLAS].deltas

    @property
    def key(self) -> Frame | None:
        return self.rings[ATLAS].key

    @property
    def newest(self) -> int | None:
        return self.rings[ATLAS].newest

    @property
    def scene(self) -> m.SceneSummary | None:
        """The newest published scene summary (atlas flavour: what v1 viewers are told)."""
        entry = self.rings[ATLAS].scene_at(None)
        return entry.summary if entry is not None else None

    def next_frame(self, baseline: int | None) -> Frame | None:
        return self.rings[ATLAS].next_frame(baseline)

    @property
    def ready(self) -> bool:
        """Whether viewers are welcomed: a meta and a frame of this epoch were taken.

        The origin publishes an epoch's metas (``meta``, then ``cells.meta`` when it offers the cell codec) before its
        first keyframe, in order on one connection.  Between the two metas the relay would offer the atlas codec
        only, and a viewer that accepts only the cell codec would be refused for good ("no common codec").  Once a
        frame came, every codec the origin offers is known; until then a viewer is told to try again.
        """
        return self.scene is not None and self._framed

    # -- what ViewerConnection asks of its service ----------------------------------------
    cells = None                   # no cell encoder here: the origin's cell frames are forwarded
    cell_viewers = 0
    drain_deadline: float | None = None    # close_viewers' own bound applies at a relay's stop

    @property
    def codecs(self) -> tuple[m.Codec, ...]:
        """Both codecs once the origin publishes the cell codec's weather in this epoch, else the atlas codec."""
        return (m.Codec.CELLS, m.Codec.ATLAS) if self.rings[CELLS].scenes else (m.Codec.ATLAS,)

    def summary(self, scene: "Scenes | None" = None, cells: bool = False) -> m.SceneSummary:
        """The origin's scene summary as published for the codec (a relay holds no Scene of its own)."""
        entry = (scene.cells if cells else scene.atlas) if scene is not None else self.rings[CELLS if cells else ATLAS].scene_at(None)
        assert entry is not None
        return entry.summary

    def newest_for(self, codec: m.Codec) -> int | None:
        return self.rings[CELLS if codec is m.Codec.CELLS else ATLAS].join_tick()

    def scene_at(self, tick: int | None) -> tuple[int, Scenes]:
        """(first tick, weathers) in force at ``tick``: the Welcome's scene and where the viewer's timeline starts."""
        atlas, cells = self.rings[ATLAS].scene_at(tick), self.rings[CELLS].scene_at(tick)
        assert atlas is not None
        # The older of the two: when one flavour's meta has not come yet, a viewer of the other is told its own entry
        # again before its next frame (harmless) rather than never (a frame paired with the weather before).
        return (min(atlas.tick, cells.tick if cells is not None else atlas.tick), Scenes(atlas, cells))

    @property
    def url(self) -> str:
        return f"{'wss' if self.ssl else 'ws'}://{self.host}:{self.port}"

    # -- life cycle ------------------------------------------------------------------------
    async def start(self) -> None:
        from nats.errors import Error as NatsError

        async def disconnected() -> None:
            self.nats_connected = False
            for ring in self.rings.values():
                ring.missed = True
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
        self._server = await serve(self._handler, self.host, self.port, compression=None, max_size=limits.MAX_CLIENT_FRAME_BYTES,
                                   ping_interval=PING_INTERVAL_S, ping_timeout=PING_TIMEOUT_S, write_limit=WRITE_LIMIT_BYTES,
                                   open_timeout=HANDSHAKE_TIMEOUT_S, close_timeout=CLOSE_TIMEOUT_S, ssl=self.ssl,
                                   create_connection=BudgetedConnection)
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("relaying weather %r from NATS %s on %s", self.weather, ",".join(self.nats.servers), self.url)
        if self.verifier is None:
            log.warning("no --nats-verify-key: this relay serves whatever anyone who may publish on %s sends (server/signing.py)",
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
        self._take(msg.subject, msg.headers or {}, msg.data)

    def _drop(self, reason: str, msg: str, *args) -> None:
        """Count a refused NATS message and log it within the log budget (a flood gives 5 lines per 10 s, then a count)."""
        self.relay_stats.dropped[reason] = self.relay_stats.dropped.get(reason, 0) + 1
        self.logs.info(reason, msg + ": dropped", *args)

    def _take(self, subj: str, headers: dict, data: bytes, live: bool = True) -> None:
        subj_shown = printable(subj, 120)
        if self.verifier is not None:
            why = self.verifier.why_not(subj, headers, data)
            if why is not None:
                self._drop("signature", "NATS message on %s has %s (not the origin's)", subj_shown, why)
                return
        try:
            epoch, tick = int(headers[H_EPOCH]), int(headers[H_TICK])
            base = int(headers[H_BASE]) if H_BASE in headers else None
            weather = int(headers[H_WEATHER]) if not subj.endswith(".meta") else tick
            if not (0 <= epoch < MAX_TICK and 0 <= tick < MAX_TICK and 0 <= weather <= tick and (base is None or 0 <= base < tick)):
                raise ValueError("out of range")
        except (KeyError, ValueError):
            self._drop("headers", "NATS message on %s without valid Flatcloud headers", subj_shown)
            return
        parts = subj.split(".")
        if len(parts) < 3 or parts[1] != self.weather:
            return
        if self.epoch is not None and epoch < self.epoch:
            self.relay_stats.stale += 1            # an older origin's frames (still retained, or in flight)
            return
        if parts[2] == "meta":
            self._take_meta(epoch, tick, data)
            return
        if epoch != self.epoch:                    # frames of an epoch whose scene we have not seen yet
            self.relay_stats.stale += 1
            self._recover()
            return
        ring = self.rings.get(parts[2])
        if ring is None:
            return                                 # a codec this relay does not know
        if parts[3:] == ["meta"]:
            update = self._scene_update(tick, data)
            if update is not None and ring.take_scene(update.tick, update.scene, data):
                for v in self.viewers:       # its SceneUpdate (and the frames it pairs) go out next (the sender)
                    v.wake.set()
        elif parts[3:4] == ["key"] and base is None and self._forwardable(subj_shown, ring.codec, data, tick, None):
            self._take_frame(ring, Frame(tick, None, data, weather), live)
        elif parts[3:4] == ["delta"] and base is not None and self._forwardable(subj_shown, ring.codec, data, tick, base):
            self._take_frame(ring, Frame(tick, base, data, weather), live)

    def _forwardable(self, subj: str, codec: str, data: bytes, tick: int, base: int | None) -> bool:
        """Whether ``data`` is the frame kind a viewer of ``codec`` may get from a server on this subject, for the
        headers' ticks: a relay forwards bytes, so an Error (or any other message) must never pass for a frame."""
        try:
            kind, frame_tick, frame_base = m.frame_kind(data)
        except m.ProtocolError as exc:
            self._drop("kind", "NATS message on %s is not a frame (%s)", subj, exc)
            return False
        want = FRAME_KINDS[codec][base is not None]
        if kind != want:
            self._drop("kind", "NATS message on %s is a %s, not a %s", subj, kind, want)
            return False
        if (frame_tick, frame_base) != (tick, base):
            self._drop("kind", "NATS message on %s holds tick %s from %s, its headers say %s from %s", subj, frame_tick, frame_base,
                       tick, base)
            return False
        return True

    def _scene_update(self, tick: int, data: bytes) -> m.SceneUpdate | None:
        try:
            update = m.decode(data)
        except m.ProtocolError as exc:
            self._drop("kind", "meta message for tick %d is not a SceneUpdate (%s)", tick, exc)
            return None
        if not isinstance(update, m.SceneUpdate):
            self._drop("kind", "meta message for tick %d is a %s, not a SceneUpdate", tick, type(update).__name__)
            return None
        return update

    def _take_meta(self, epoch: int, tick: int, data: bytes) -> None:
        update = self._scene_update(tick, data)
        if update is None:
            return
        if epoch != self.epoch:
            if self.epoch is not None:
                self.relay_stats.epochs += 1
                log.info("the origin restarted (epoch %d -> %d): every viewer reconnects", self.epoch, epoch)
                for v in list(self.viewers):
                    v.session.close_with(m.ErrorCode.SHUTTING_DOWN, "the origin restarted (new epoch); reconnect")
                    v.wake.set()
            self.epoch = epoch
            self._framed = False
            for ring in self.rings.values():
                ring.clear()
        if self.rings[ATLAS].take_scene(update.tick, update.scene, data):
            for v in self.viewers:       # its SceneUpdate goes out before the next frame (the sender)
                v.wake.set()

    def _take_frame(self, ring: CodecRing, f: Frame, live: bool = True) -> None:
        self._framed = True
        newest = ring.scenes[-1].tick if ring.scenes else None
        if (newest is None or f.weather > newest) and (ring.codec, self.epoch, f.weather) not in self._weather_read:
            # a weather whose meta has not come: it may have been lost on the way (a slow consumer) while the stream
            # holds it; read it once (the frame is held, not served, until its meta is taken)
            if len(self._weather_read) > 4 * SCENE_TIMELINE:
                self._weather_read.clear()
            self._weather_read.add((ring.codec, self.epoch, f.weather))
            self._recover(again=True)
        if ring.take_frame(f):
            if ring.codec == ATLAS and f.base_tick is not None:
                self.stats.record_tick(0.0)
            for v in self.viewers:
                v.wake.set()
        if f.base_tick is None and live:
            self._gap_read.discard(ring.codec)     # the origin's keyframe came live: a later gap may read again
        if ring.broken:
            ring.broken = False
            self._gap(ring)

    def _gap(self, ring: CodecRing) -> None:
        """The chain broke: read the retained keyframe and the deltas after it now rather than wait for the next one.

        A weather change may have been lost with the frames, so the codec's timeline starts over at the meta read back
        (``missed``): a cell keyframe older than it is not served.  One read per codec until a keyframe comes live, so a
        hole the stream does not fill either (the origin dropped those frames) costs one read, not one per delta.
        """
        ring.missed = True
        if ring.codec not in self._gap_read:
            self._gap_read.add(ring.codec)
            self._recover(again=True)

    def _nats_error(self, exc: Exception) -> None:
        """nats-py dropped messages of ours (a slow consumer): treat it as a gap in every codec."""
        from nats.errors import SlowConsumerError

        if isinstance(exc, SlowConsumerError):
            self.relay_stats.slow_consumer += 1
            for ring in self.rings.values():
                ring.missed = True
            self._recover(again=True)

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
                        if codec != ATLAS:
                            got.append(await self._js.get_last_msg(stream, subject(self.weather, codec, "meta")))
                        key = await self._js.get_last_msg(stream, subject(self.weather, codec, "key"))
                        got.append(key)
                        if epoch == str((key.headers or {}).get(H_EPOCH)):
                            t = int(key.headers[H_TICK])
                            while True:
                                t += 1
                                got.append(await self._js.get_last_msg(stream, subject(self.weather, codec, "delta", t)))
                    except NotFoundError:
                        pass
            for msg in got:
                self._take(msg.subject, msg.headers or {}, msg.data, live=False)
        except (NatsError, OSError, asyncio.TimeoutError) as exc:
            log.warning("could not read the stream's last values (%s: %s); live frames only", type(exc).__name__, exc)
        finally:
            held, self._buffer = self._buffer or [], None
            for subj, headers, data in held:
                self._take(subj, headers, data)
            for v in self.viewers:
                v.wake.set()
        if self._recover_again:
            self._recover_again = False
            self._recovering = asyncio.get_running_loop().create_task(self._read_last_values(), name="flatcloud-relay-recover")

    # -- viewers ---------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        ip = ws.remote_address[0] if ws.remote_address else "?"
        self._per_ip[ip] = self._per_ip.get(ip, 0) + 1
        try:
            await RelayConnection(self, ws, ip).serve()   # type: ignore[arg-type]  # the service a connection needs, duck-typed
        finally:
            self._per_ip[ip] -= 1
            if not self._per_ip[ip]:
                del self._per_ip[ip]


class RelayConnection(ViewerConnection):
    """The daemon's viewer connection, with a sender that forwards the origin's frames."""

    service: RelayService       # type: ignore[assignment]

    async def serve(self) -> None:
        if not self.service.ready:           # nothing (or only a meta) from the origin yet: the viewer retries (or fails over)
            await self._refuse(m.ErrorCode.SHUTTING_DOWN, "the relay has no stream from the origin yet; try again")
            return
        await super().serve()

    async def _send_loop(self) -> None:
        viewer, relay = self.viewer, self.service
        assert viewer is not None                  # the sender starts once the viewer is welcomed
        session = viewer.session
        cells = viewer.codec is m.Codec.CELLS
        ring = relay.rings[CELLS if cells else ATLAS]
        try:
            while await self._woken():
                while not session.closed:
                    f = ring.next_frame(viewer.baseline, viewer.scene_tick)
                    if f is None:
                        break
                    # Every weather with first tick in (told, f.tick] goes out before the frame (proto/README.md
                    # "Cell codec stream"); a cell viewer that may have missed one the relay does not know gets a keyframe.
                    updates, forgotten = ring.updates(viewer.scene_tick, f.tick, viewer.baseline)
                    if forgotten and cells and f.base_tick is not None:
                        viewer.baseline = None
                        continue
                    for entry in updates:
                        session.send_encoded(entry.data)
                        viewer.scene_tick = entry.tick
                    weather = ring.weather_of(f.tick)          # next_frame serves paired frames only: f.weather's entry
                    assert weather is not None and weather.tick == f.weather
                    if not updates and viewer.scene_tick != weather.tick:
                        session.send_encoded(weather.data)     # told another first tick (a flavour's meta came late)
                        viewer.scene_tick = weather.tick
                    if f.base_tick is None:
                        viewer.keyframes_sent += 1
                        if viewer.baseline is not None:
                            viewer.skipped += max(0, f.tick - viewer.baseline - 1)
                    await self._deliver(f.data, f.tick)
        except websockets.ConnectionClosed:
            pass

    def _weather_change(self, req: m.WeatherChange) -> m.ChangeResult:
        self.service.stats.reject("change_at_relay")
        name = self.viewer.name if self.viewer is not None else "?"
        self.logs.info("change refused", "weather change %d from %r refused: sent to a relay", req.request_id, name)
        return m.ChangeResult(req.request_id, False, "this is a relay: send weather changes to the origin server (flatcloud control ORIGIN_URL)")


# -- operations endpoints ------------------------------------------------------------------

class RelayCollector:
    def __init__(self, relay: RelayService) -> None:
        self.relay = relay

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        r, st, rs = self.relay, self.relay.stats, self.relay.relay_stats
        yield GaugeMetricFamily("flatcloud_viewers", "Viewers connected", value=len(r.viewers))
        yield GaugeMetricFamily("flatcloud_tick", "Newest tick held", value=r.newest or 0)
        yield GaugeMetricFamily("flatcloud_relay_nats_connected", "1 while connected to NATS", value=int(r.nats_connected))
        yield CounterMetricFamily("flatcloud_relay_frames_received", "Frames received from NATS", value=rs.received)
        yield CounterMetricFamily("flatcloud_relay_bytes_received", "Frame bytes received from NATS", value=rs.received_bytes)
        per_codec = CounterMetricFamily("flatcloud_relay_codec_bytes_received", "Frame bytes received from NATS per codec",
                                        labels=["codec"])
        for codec in CODECS:
            per_codec.add_metric([codec], rs.codec_bytes.get(codec, 0))
        yield per_codec
        yield CounterMetricFamily("flatcloud_relay_gaps", "Times the chain of deltas broke (waited for a keyframe)", value=rs.gaps)
        yield CounterMetricFamily("flatcloud_relay_epochs", "Origin restarts seen", value=rs.epochs)
        yield CounterMetricFamily("flatcloud_relay_slow_consumer_drops", "Messages nats-py dropped while the relay was behind",
                                  value=rs.slow_consumer)
        yield CounterMetricFamily("flatcloud_relay_recoveries", "Reads of the stream's last values", value=rs.recoveries)
        dropped = CounterMetricFamily("flatcloud_relay_dropped", "NATS messages refused (signature, headers, kind)", labels=["reason"])
        for reason in ("signature", "headers", "kind"):
            dropped.add_metric([reason], rs.dropped.get(reason, 0))
        yield dropped
        yield CounterMetricFamily("flatcloud_connections", "Viewers accepted since start", value=st.connects)
        yield CounterMetricFamily("flatcloud_bytes_sent", "Frame bytes sent to viewers", value=st.bytes_sent + sum(v.bytes_sent for v in r.viewers))
        yield CounterMetricFamily("flatcloud_frames_skipped", "Ticks viewers skipped", value=st.skipped + sum(v.skipped for v in r.viewers))
        yield CounterMetricFamily("flatcloud_keyframes_sent", "Keyframes sent", value=st.keyframes + sum(v.keyframes_sent for v in r.viewers))
        yield CounterMetricFamily("flatcloud_resyncs", "Keyframes viewers asked for", value=st.resyncs)
        rej = CounterMetricFamily("flatcloud_rejections", "Connections or requests refused", labels=["reason"])
        for reason, n in sorted(st.rejected.items()):
            rej.add_metric([reason], n)
        yield rej


class RelayOps(OpsServer):
    """/healthz and /metrics for a relay: the daemon's endpoints over the relay's figures."""

    STALL_S = 5.0

    def __init__(self, relay: RelayService, host: str, port: int) -> None:
        from prometheus_client import CollectorRegistry

        super().__init__(relay, host, port)
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(RelayCollector(relay))

    def healthy(self) -> tuple[bool, str]:
        r = self.service
        if not r.nats_connected:
            return False, "NATS disconnected"
        if not r.ready:
            return False, "no stream from the origin yet"
        period = 1.0 / r.scene.tick_hz
        limit = max(self.STALL_S, 20 * period)
        age = time.monotonic() - r.relay_stats.last_frame_at
        if age > limit:
            return False, f"stream stalled: last frame {age:.1f} s ago (limit {limit:.1f} s)"
        return True, f"ok tick {r.newest} epoch {r.epoch} viewers {len(r.viewers)}"


async def run_relay(nats: NatsOptions, weather: str, *, host: str, port: int, tokens: Tokens | None, max_viewers: int,
                    max_per_ip: int, ssl_context, ops_host: str, ops_port: int | None, port_file: str | None,
                    verifier=None) -> int:
    """``flatcloud relay``: serve until SIGINT/SIGTERM."""
    relay = RelayService(nats, weather, host, port, tokens=tokens, max_viewers=max_viewers, max_per_ip=max_per_ip, ssl=ssl_context,
                         verifier=verifier)
    guard_accept_errors(relay.stats, log)
    try:
        await relay.start()
    except OSError as exc:
        await relay.stop()
        raise CannotListen(f"cannot serve on {host}:{port}: {exc}") from None
    except BaseException:
        await relay.stop()
        raise
    ops = None
    try:
        ops = await start_ops(RelayOps(relay, ops_host, ops_port) if ops_port is not None else None, ops_host, ops_port)
        write_port_file(port_file, relay.port, ops)
        await until_stopped()
        log.info("signal received: shutting down")
    finally:
        await relay.stop()
        if ops is not None:
            await ops.stop()
    return 0
