"""The relay's pure core: NATS messages in, the frame table and what the shell must do out (no I/O, no event loop).

The shell (:mod:`flatcloud.server.fanout.relay`) subscribes to NATS, reads JetStream and runs the WebSocket server;
it hands every message to :meth:`RelayCore.take` and carries out the :class:`Effects` it returns (wake the viewers'
senders, read the stream's last values, close the viewers of an older epoch).  Its senders ask
:meth:`CodecRing.next_send` what a viewer gets next.  So every decision below is tested by feeding messages
(tests/server/fanout/test_relay_ring.py), with no NATS and no sockets.

Theory of operation
-------------------
The origin (``serve --nats``, :mod:`flatcloud.server.fanout.publisher`) publishes
each tick's delta, a keyframe every few ticks and the scene summary, for
each codec it offers (``atlas`` and, for every scene the cell codec serves,
``cells``), to one stream per weather.  A relay subscribes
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
(:class:`~flatcloud.server.serve.connection.ViewerConnection`); only the sender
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
(``verifier``, server/fanout/signing.py) a message whose Ed25519 signature fails is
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

import logging
from collections import OrderedDict
from dataclasses import dataclass

from flatcloud.proto import messages
from flatcloud.proto.limits import LOG_LINES_PER_WINDOW, LOG_WINDOW_S
from flatcloud.server.fanout.nats_stream import H_BASE, H_EPOCH, H_TICK, H_WEATHER, TOKEN_CODECS
from flatcloud.server.serve.budget import LogBudget, printable
from flatcloud.server.fanout.ring import ATLAS, CELLS, CODECS, RING_TICKS, SCENE_TIMELINE, CodecRing, Frame, RelayStats, SceneEntry
from flatcloud.server.sim.state import MAX_TICK

log = logging.getLogger("flatcloud.relay")

#: codec -> (the keyframe's kind, the delta's kind): the only frames a relay forwards (``messages.frame_kind``)
FRAME_KINDS = {ATLAS: ("keyframe", "delta"), CELLS: ("cell_keyframe", "cell_delta")}


@dataclass(frozen=True)
class Scenes:
    """What ``RelayService.scene_at`` gives a joiner: the weather in force for each codec's viewers."""

    atlas: SceneEntry | None
    cells: SceneEntry | None


@dataclass
class Effects:
    """What the shell must do after a message: wake the senders, read the stream's last values, close old viewers.

    ``read``: None, no read; False, read unless one is under way; True, read, and once more after one under way
    (what a read under way brings back may predate the gap that asks).  ``restarted``: the origin's new epoch.
    """

    wake: bool = False
    read: bool | None = None
    restarted: int | None = None
    ticked: bool = False        # an atlas delta came: the origin's tick advanced (the shell's tick counter)

    def ask_read(self, again: bool) -> None:
        self.read = again if self.read is None else (self.read or again)


class RelayCore:
    """One weather's frames as a relay holds them: the epoch, a :class:`CodecRing` per codec, and what to do next.

    ``verifier`` (server/fanout/signing.py) takes only the origin's signed messages.  Nothing here does I/O: the shell
    feeds :meth:`take` what NATS delivers (and what its reads of JetStream bring back, ``live=False``).
    """

    def __init__(self, weather: str, ring_ticks: int = RING_TICKS, verifier=None, logs: LogBudget | None = None) -> None:
        self.weather, self.ring_ticks, self.verifier = weather, ring_ticks, verifier
        self.logs = logs or LogBudget(log, LOG_LINES_PER_WINDOW, LOG_WINDOW_S, level=logging.WARNING)   # junk: bounded
        self.stats = RelayStats()
        self.epoch: int | None = None
        #: codec -> its frames and weather timeline (the cell codec's once the origin publishes it)
        self.rings: dict[messages.Codec, CodecRing] = {c: CodecRing(c, ring_ticks, c == CELLS, self.stats) for c in CODECS}
        self._gap_read: set[messages.Codec] = set()        # codecs whose gap was answered by a read (again only after a live keyframe)
        self._scene_reads: set[tuple[messages.Codec, int | None, int]] = set()   # (codec, epoch, first tick) metas read
        self._framed = False                    # a frame of this epoch was taken (see ``ready``)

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
    def scene(self) -> messages.SceneSummary | None:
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

    @property
    def codecs(self) -> tuple[messages.Codec, ...]:
        """Both codecs once the origin publishes the cell codec's weather in this epoch, else the atlas codec."""
        return (messages.Codec.CELLS, messages.Codec.ATLAS) if self.rings[CELLS].scenes else (messages.Codec.ATLAS,)

    def ring_for(self, codec: messages.Codec) -> CodecRing:
        return self.rings[CELLS if codec is CELLS else ATLAS]

    def summary(self, scene: Scenes | None = None, cells: bool = False) -> messages.SceneSummary:
        """The origin's scene summary as published for the codec (a relay holds no Scene of its own)."""
        entry = (scene.cells if cells else scene.atlas) if scene is not None else self.rings[CELLS if cells else ATLAS].scene_at(None)
        assert entry is not None
        return entry.summary

    def newest_for(self, codec: messages.Codec) -> int | None:
        return self.ring_for(codec).join_tick()

    def scene_at(self, tick: int | None) -> tuple[int, Scenes]:
        """(first tick, weathers) in force at ``tick``: the Welcome's scene and where the viewer's timeline starts."""
        atlas, cells = self.rings[ATLAS].scene_at(tick), self.rings[CELLS].scene_at(tick)
        assert atlas is not None
        # The older of the two: when one flavour's meta has not come yet, a viewer of the other is told its own entry
        # again before its next frame (harmless) rather than never (a frame paired with the weather before).
        return (min(atlas.tick, cells.tick if cells is not None else atlas.tick), Scenes(atlas, cells))

    # -- what NATS tells the shell ---------------------------------------------------------
    def disconnected(self) -> None:
        """NATS went away: the next meta starts every codec's timeline over (a change meanwhile is not known)."""
        for ring in self.rings.values():
            ring.missed = True

    def slow_consumer(self) -> Effects:
        """nats-py dropped messages of ours (a slow consumer): a gap in every codec."""
        self.stats.slow_consumer += 1
        self.disconnected()
        effects = Effects()
        effects.ask_read(True)
        return effects

    # -- messages --------------------------------------------------------------------------
    def take(self, subj: str, headers: dict, data: bytes, live: bool = True) -> Effects:
        """One message as NATS delivered it (``live``) or as a read of JetStream brought it back."""
        effects = Effects()
        subj_shown = printable(subj, 120)
        if self.verifier is not None:
            why = self.verifier.why_not(subj, headers, data)
            if why is not None:
                self._drop("signature", "NATS message on %s has %s (not the origin's)", subj_shown, why)
                return effects
        try:
            epoch, tick = int(headers[H_EPOCH]), int(headers[H_TICK])
            base = int(headers[H_BASE]) if H_BASE in headers else None
            weather_tick = int(headers[H_WEATHER]) if not subj.endswith(".meta") else tick
            if not (0 <= epoch < MAX_TICK and 0 <= tick < MAX_TICK and 0 <= weather_tick <= tick and (base is None or 0 <= base < tick)):
                raise ValueError("out of range")
        except (KeyError, ValueError):
            self._drop("headers", "NATS message on %s without valid Flatcloud headers", subj_shown)
            return effects
        parts = subj.split(".")
        if len(parts) < 3 or parts[1] != self.weather:
            return effects
        if self.epoch is not None and epoch < self.epoch:
            self.stats.stale += 1                  # an older origin's frames (still retained, or in flight)
            return effects
        if parts[2] == "meta":
            self._take_meta(epoch, tick, data, effects)
            return effects
        if epoch != self.epoch:                    # frames of an epoch whose scene we have not seen yet
            self.stats.stale += 1
            effects.ask_read(False)
            return effects
        codec = TOKEN_CODECS.get(parts[2])
        ring = self.rings.get(codec) if codec is not None else None
        if ring is None:
            return effects                         # a codec this relay does not know
        if parts[3:] == ["meta"]:
            update = self._scene_update(tick, data)
            if update is not None and ring.take_scene(update.tick, update.scene, data):
                effects.wake = True                # its SceneUpdate (and the frames it pairs) go out next (the sender)
        elif parts[3:4] == ["key"] and base is None and self._forwardable(subj_shown, ring.codec, data, tick, None):
            self._take_frame(ring, Frame(tick, None, data, weather_tick), live, effects)
        elif parts[3:4] == ["delta"] and base is not None and self._forwardable(subj_shown, ring.codec, data, tick, base):
            self._take_frame(ring, Frame(tick, base, data, weather_tick), live, effects)
        return effects

    def _drop(self, reason: str, msg: str, *args) -> None:
        """Count a refused NATS message and log it within the log budget (a flood gives 5 lines per 10 s, then a count)."""
        self.stats.dropped[reason] = self.stats.dropped.get(reason, 0) + 1
        self.logs.info(reason, msg + ": dropped", *args)

    def _forwardable(self, subj: str, codec: messages.Codec, data: bytes, tick: int, base: int | None) -> bool:
        """Whether ``data`` is the frame kind a viewer of ``codec`` may get from a server on this subject, for the
        headers' ticks: a relay forwards bytes, so an Error (or any other message) must never pass for a frame."""
        try:
            kind, frame_tick, frame_base = messages.frame_kind(data)
        except messages.ProtocolError as exc:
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

    def _scene_update(self, tick: int, data: bytes) -> messages.SceneUpdate | None:
        try:
            update = messages.decode(data)
        except messages.ProtocolError as exc:
            self._drop("kind", "meta message for tick %d is not a SceneUpdate (%s)", tick, exc)
            return None
        if not isinstance(update, messages.SceneUpdate):
            self._drop("kind", "meta message for tick %d is a %s, not a SceneUpdate", tick, type(update).__name__)
            return None
        return update

    def _take_meta(self, epoch: int, tick: int, data: bytes, effects: Effects) -> None:
        update = self._scene_update(tick, data)
        if update is None:
            return
        if epoch != self.epoch:
            if self.epoch is not None:
                self.stats.epochs += 1
                log.info("the origin restarted (epoch %d -> %d): every viewer reconnects", self.epoch, epoch)
                effects.restarted = epoch
                effects.wake = True
            self.epoch = epoch
            self._framed = False
            for ring in self.rings.values():
                ring.clear()
        if self.rings[ATLAS].take_scene(update.tick, update.scene, data):
            effects.wake = True                    # its SceneUpdate goes out before the next frame (the sender)

    def _take_frame(self, ring: CodecRing, f: Frame, live: bool, effects: Effects) -> None:
        self._framed = True
        newest = ring.scenes[-1].tick if ring.scenes else None
        if (newest is None or f.weather_tick > newest) and (ring.codec, self.epoch, f.weather_tick) not in self._scene_reads:
            # a weather whose meta has not come: it may have been lost on the way (a slow consumer) while the stream
            # holds it; read it once (the frame is held, not served, until its meta is taken)
            if len(self._scene_reads) > 4 * SCENE_TIMELINE:
                self._scene_reads.clear()
            self._scene_reads.add((ring.codec, self.epoch, f.weather_tick))
            effects.ask_read(True)
        if ring.take_frame(f):
            effects.wake = True
            effects.ticked = ring.codec == ATLAS and f.base_tick is not None
        if f.base_tick is None and live:
            self._gap_read.discard(ring.codec)     # the origin's keyframe came live: a later gap may read again
        if ring.broken:
            ring.broken = False
            self._gap(ring, effects)

    def _gap(self, ring: CodecRing, effects: Effects) -> None:
        """The chain broke: read the retained keyframe and the deltas after it now rather than wait for the next one.

        A weather change may have been lost with the frames, so the codec's timeline starts over at the meta read back
        (``missed``): a cell keyframe older than it is not served.  One read per codec until a keyframe comes live, so a
        hole the stream does not fill either (the origin dropped those frames) costs one read, not one per delta.
        """
        ring.missed = True
        if ring.codec not in self._gap_read:
            self._gap_read.add(ring.codec)
            effects.ask_read(True)
