"""The frames a relay holds for one codec: the deltas, the joinable keyframe, the weather timeline.

A :class:`CodecRing` is the table :class:`~flatcloud.server.fanout.relay_core.RelayCore` keeps per codec (see its
module for the theory of operation); :meth:`CodecRing.next_send` is what a viewer's sender asks.  Plain code: no I/O.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field

from flatcloud.proto import messages

log = logging.getLogger("flatcloud.relay")

RING_TICKS = 256            # deltas held per codec (a viewer further behind gets the keyframe)
ATLAS, CELLS = messages.Codec.ATLAS, messages.Codec.CELLS
CODECS = (ATLAS, CELLS)
SCENE_TIMELINE = 256        # weathers remembered per codec (as the origin's service does)


@dataclass(frozen=True)
class Frame:
    """One frame as published: its tick, its base tick (None: a keyframe), the bytes the origin encoded, and the first
    tick of the weather it was encoded under (its ``Flatcloud-Weather`` header)."""

    tick: int
    base_tick: int | None
    data: bytes
    weather_tick: int


@dataclass(frozen=True)
class SceneEntry:
    """A weather as a codec's viewers are told it: in force from ``tick``; ``data`` the origin's SceneUpdate bytes."""

    tick: int
    summary: messages.SceneSummary
    data: bytes


class CodecRing:
    """One codec's frames as published: the deltas, the joinable keyframe, and the weather timeline.

    ``scenes`` holds the weathers published for this codec (its meta subject), oldest first; the
    timeline is known from ``known_from`` on (the first meta this relay read, or the one read back
    after a NATS reconnect: a change during the outage is not known).  With ``strict`` (the cell
    codec, whose viewers must know the weather of every step) a keyframe is served only at a tick
    whose weather is known and that the viewer's told weather covers (``min_key``).
    """

    def __init__(self, codec: messages.Codec, ring_ticks: int, strict: bool, stats: "RelayStats") -> None:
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
    def take_scene(self, tick: int, summary: messages.SceneSummary, data: bytes) -> bool:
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

    def scene_in_force(self, tick: int) -> SceneEntry | None:
        """The weather this relay knows to be in force at ``tick`` (None: older than the known timeline)."""
        held = [e for e in self.scenes if e.tick <= tick]
        return held[-1] if held else None

    def paired(self, f: Frame) -> bool:
        """Whether ``f`` may be served: the weather known in force at its tick is the one it was encoded under.

        A frame whose meta was lost or has not come yet (it names a first tick the timeline lacks), or one older than
        a timeline that started over, is held in the ring but not served until (unless) its meta is taken."""
        entry = self.scene_in_force(f.tick)
        return entry is not None and entry.tick == f.weather_tick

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
                log.info("%s delta %d -> %d does not follow tick %d: reading the retained keyframe", self.codec.name.lower(), f.base_tick,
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


    def next_send(self, baseline: int | None, told: int) -> "Send | None":
        """What a viewer at ``baseline``, told the weather of tick ``told``, is sent next (None: nothing yet).

        Every weather with first tick in (told, frame's tick] goes out before the frame (proto/README.md "Cell codec
        stream"); a cell viewer that may have missed one this relay does not know is re-keyed instead
        (``Send.frame`` None: drop the baseline and ask again)."""
        f = self.next_frame(baseline, told)
        if f is None:
            return None
        updates, forgotten = self.updates(told, f.tick, baseline)
        if forgotten and self.strict and f.base_tick is not None:
            return Send((), None)
        weather = self.scene_in_force(f.tick)         # next_frame serves paired frames only: f.weather_tick's entry
        assert weather is not None and weather.tick == f.weather_tick
        if not updates and told != weather.tick:
            updates = [weather]                        # told another first tick (a flavour's meta came late)
        return Send(tuple(updates), f)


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
    codec_bytes: dict = field(default_factory=dict)     # messages.Codec -> frame bytes received


@dataclass(frozen=True)
class Send:
    """One step of a viewer's sender: the SceneUpdates to send first (in order), then ``frame`` (None: re-key)."""

    scenes: tuple[SceneEntry, ...]
    frame: Frame | None
