"""The replay's core: a recording in, the messages an origin would publish for it out (no sockets, no event loop; the
file is read through its :class:`~flatcloud.recording.format.Reader` and the clock is injected).

A replay serves a recording the way a relay serves an origin (server/fanout/relay_core.py): the
:class:`Feeder` turns the recording's entries into what the origin's publisher (server/fanout/publisher.py)
puts on NATS, each a :class:`Publish` (subject, headers, bytes) that the replay service hands to a
:class:`~flatcloud.server.fanout.relay_core.RelayCore`, whose rings and senders serve the viewers.

* **Cell codec** (recordings of the cell stream): the recorded frames, as they were sent: the deltas
  (one step each), and as joinable keyframes the server's and the recorder's seek points.  A recorded delta
  of several steps (the recorder fell behind) is applied but not forwarded: cell viewers wait for the
  next keyframe, as after any gap.
* **Atlas codec**: rebuilt.  A replica of the recording (a CellReplica runs the exact integer smoothing)
  gives the atlas of every tick; a :class:`~flatcloud.server.encode.encoder.DeltaEncoder` encodes it as the
  origin does: a delta each tick, a keyframe every ``keyframe_every`` ticks and after a gap.
* **Weather**: the SceneUpdates in the recording, published as the metas (the atlas flavour without
  the cell settings, what protocol-v1 viewers are told), each frame paired with the first tick of
  the weather in force at its tick.

:meth:`Feeder.start` opens a segment (one epoch of the recorded origin) at the seek point at or before a tick
and runs up to it; :meth:`Feeder.next` gives the next tick's messages.  Every frame is checked by its replica
(hashes): a frame that does not apply is never forwarded; the replica waits for the next keyframe.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.replica import AtlasReplica
from flatcloud.proto import messages
from flatcloud.proto.limits import LOG_LINES_PER_WINDOW, LOG_WINDOW_S
from flatcloud.recording.format import SEEK, Entry, Reader, RecordingError, SeekPoint
from flatcloud.recording.playback import apply
from flatcloud.server.encode.encoder import DeltaEncoder
from flatcloud.server.fanout.nats_stream import H_BASE, H_EPOCH, H_TICK, H_WEATHER, subject
from flatcloud.server.serve.budget import LogBudget

log = logging.getLogger("flatcloud.replay")

#: atlas keyframes every this many ticks unless told (what the relays' joiners start from)
ATLAS_KEYFRAME_EVERY = 100


@dataclass(frozen=True)
class Publish:
    """One message as the origin's publisher would put it on NATS."""

    subject: str
    headers: dict
    data: bytes


@dataclass
class FeederStats:
    frames: int = 0              # recorded frames read
    refused: int = 0             # frames that did not apply (a corrupt recording, a gap): not served
    atlas_frames: int = 0        # atlas frames encoded (once each, whatever the number of viewers)


class Feeder:
    """Turn ``reader``'s recording into the messages of weather ``weather``, epoch by epoch."""

    def __init__(self, reader: Reader, weather: str = "replay", *, zstd_level: int = 1,
                 keyframe_every: int | None = None, clock: Callable[[], int] | None = None) -> None:
        self.reader, self.weather = reader, weather
        #: the frames' ``sent_at_us`` (µs since the Unix epoch): when the replay serves them, as a live origin stamps them
        self.clock = clock or (lambda: int(time.time() * 1e6))
        self.cells = reader.info.codec == "cells"
        # the atlas codec's keyframes come as often as the recording's seek points (a joiner's deltas stay as few)
        self.zstd_level, self.keyframe_every = zstd_level, keyframe_every or reader.info.keyframe_every or ATLAS_KEYFRAME_EVERY
        self.seek_points, self.segments = reader.scan()
        if not self.seek_points:
            raise RecordingError(f"{reader.path}: no seek point: the recording holds no complete keyframe")
        self.stats = FeederStats()
        self._logs = LogBudget(log, LOG_LINES_PER_WINDOW, LOG_WINDOW_S, level=logging.WARNING)   # a corrupt file: bounded
        self.epoch = 0
        self.tick: int | None = None
        self.ended = False
        self._entries: Iterator[Entry] = iter(())
        self._timeline: list[tuple[int, messages.SceneSummary]] = []
        self._replica: CellReplica | AtlasReplica | None = None
        self._encoder: DeltaEncoder | None = None
        self._last_key = 0

    # -- where to start -----------------------------------------------------------------------
    def ticks(self) -> list[tuple[int, int]]:
        """(first, last) tick of each segment that holds a seek point."""
        held = {p.segment for p in self.seek_points}
        return [(a, b) for s, (a, b) in enumerate(self.segments) if s in held and a >= 0]

    def point_for(self, tick: int | None, segment: int | None = None) -> SeekPoint:
        """The seek point a start at ``tick`` begins from (the first of the first segment if None)."""
        if tick is None:
            return self.seek_points[0] if segment is None else next(p for p in self.seek_points if p.segment == segment)
        for s, (first, last) in enumerate(self.segments):
            points = [p for p in self.seek_points if p.segment == s and p.tick <= tick]
            if first <= tick <= last and points:
                return points[-1]
        spans = ", ".join(f"{a}..{b}" for a, b in self.ticks())
        raise RecordingError(f"{self.reader.path}: tick {tick} is not in the recording (ticks {spans})")

    def start(self, epoch: int, tick: int | None = None, segment: int | None = None) -> list[Publish]:
        """A new epoch from the seek point at or before ``tick``; the messages that bring a joiner to ``tick``."""
        point = self.point_for(tick, segment)
        self.epoch, self.ended, self.segment = epoch, False, point.segment
        self._entries = self.reader.entries(point.log_time)
        self._timeline, self._replica, self._encoder, self.tick = [], None, None, None
        out = self._open(point)
        while tick is not None and self.tick is not None and self.tick < tick and not self.ended:
            out.extend(self.next())
        return out

    def _open(self, point: SeekPoint) -> list[Publish]:
        """Read the seek point: its weather and keyframe start the replica and the metas and keys."""
        scene_entry = key_entry = None
        for entry in self._entries:
            if entry.channel != SEEK:
                continue
            if isinstance(entry.message, messages.SceneUpdate):
                scene_entry = entry
            elif scene_entry is not None and getattr(entry.message, "tick", None) == point.tick:
                key_entry = entry
                break
        if scene_entry is None or key_entry is None:
            raise RecordingError(f"{self.reader.path}: the seek point at tick {point.tick} is incomplete")
        update = scene_entry.message
        assert isinstance(update, messages.SceneUpdate)
        out = self._scene(update.tick, update.scene)
        out.extend(self._frame(key_entry.message))
        if self.tick is None:
            raise RecordingError(f"{self.reader.path}: the keyframe of the seek point at tick {point.tick} does not apply")
        return out

    # -- ticks ----------------------------------------------------------------------------------
    def next(self) -> list[Publish]:
        """The messages of the next recorded tick ([] and ``ended`` at the end of the segment)."""
        out: list[Publish] = []
        for entry in self._entries:
            msg = entry.message
            if entry.channel == SEEK:
                if not isinstance(msg, (messages.CellKeyframe, messages.Keyframe)) or self._replica is None:
                    continue
                if not self._replica.valid or self._replica.tick != msg.tick:
                    self.stats.frames += 1
                    out.extend(self._frame(msg))            # the replica lost the chain (a frame refused): start again here
                    if self._replica.valid:
                        return out
                elif self.cells:
                    out.append(Publish(subject(self.weather, "cells", "key"),       # a joinable key of the tick just served
                                       self._headers(msg.tick, None, self.weather_tick(msg.tick)), self._stamped(msg)))
                continue
            if isinstance(msg, messages.Welcome):
                self.ended = True                       # the next segment: a new epoch (the caller starts it)
                return out
            if isinstance(msg, messages.SceneUpdate):
                out.extend(self._scene(msg.tick, msg.scene))
            elif isinstance(msg, messages.FRAME_MESSAGES):
                self.stats.frames += 1
                out.extend(self._frame(msg))
                return out
        self.ended = True
        return out

    # -- what the origin publishes ------------------------------------------------------------
    def _headers(self, tick: int, base: int | None, weather_tick: int) -> dict:
        h = {H_EPOCH: str(self.epoch), H_TICK: str(tick), H_WEATHER: str(weather_tick)}
        if base is not None:
            h[H_BASE] = str(base)
        return h

    def weather_tick(self, tick: int) -> int:
        held = [t for t, _ in self._timeline if t <= tick]
        return held[-1] if held else self._timeline[0][0]

    def _scene(self, first: int, scene: messages.SceneSummary) -> list[Publish]:
        if self._timeline and first <= self._timeline[-1][0]:
            return []                                   # the seek point's weather, told again by the stream
        self._timeline.append((first, scene))
        if self._replica is None:
            layout = scene.layout
            self._replica = CellReplica(layout, scene) if self.cells else AtlasReplica(layout)
            self._encoder = DeltaEncoder(layout, self.zstd_level)
        elif isinstance(self._replica, CellReplica):
            self._replica.scene_update(first, scene)
        atlas = dataclasses.replace(scene, cells=None)
        out = [Publish(subject(self.weather, "meta"), self._headers(first, None, first),
                       messages.encode(messages.SceneUpdate(first, atlas)))]
        if self.cells:
            out.append(Publish(subject(self.weather, "cells", "meta"), self._headers(first, None, first),
                               messages.encode(messages.SceneUpdate(first, scene))))
        return out

    def _frame(self, msg) -> list[Publish]:
        replica, encoder = self._replica, self._encoder
        if replica is None or encoder is None:
            raise RecordingError(f"{self.reader.path}: a frame before any weather")
        before = replica.tick if replica.valid else None
        newest = encoder.newest
        if newest is not None and msg.tick <= newest:     # within a segment ticks only go forward: a damaged file
            return self._refused(msg, f"it does not come after tick {newest}, already served")
        try:
            applied = apply(replica, msg)
        except (messages.ProtocolError, ValueError) as exc:
            return self._refused(msg, str(exc))
        if not applied.hash_ok:
            return self._refused(msg, "its hash does not match the atlas it makes")
        tick, out, now = applied.tick, [], self.clock()
        weather = self.weather_tick(tick)
        if self.cells:
            base = getattr(msg, "base_tick", None)
            if base is None or (base == before and tick == base + 1):
                out.append(Publish(subject(self.weather, "cells", "key" if base is None else "delta", *(() if base is None else (tick,))),
                                   self._headers(tick, base, weather), self._stamped(msg, now)))
        prev = encoder.newest
        encoder.push(tick, replica.atlas, now)
        if prev is not None and tick == prev + 1 and before == prev:
            delta = encoder.frame_for(prev)
            assert delta is not None
            out.append(Publish(subject(self.weather, "atlas", "delta", tick), self._headers(tick, prev, weather), delta.data))
            self.stats.atlas_frames += 1
        if prev is None or tick != prev + 1 or before != prev or tick - self._last_key >= self.keyframe_every:
            key = encoder.frame_for(None)
            assert key is not None
            self._last_key = tick
            self.stats.atlas_frames += 1
            out.append(Publish(subject(self.weather, "atlas", "key"), self._headers(tick, None, weather), key.data))
        self.tick = tick
        return out

    @property
    def layout(self):
        """The recording's atlas layout (once started)."""
        assert self._replica is not None, "started"
        return self._replica.layout

    def atlas(self, tick: int):
        """The atlas served at ``tick`` while the atlas encoder holds it (None after, or before the first)."""
        return self._encoder.atlas(tick) if self._encoder is not None else None

    def _stamped(self, msg, now: int | None = None) -> bytes:
        """The recorded frame as it is served now: the same payload and hash, stamped with the time it goes out."""
        return messages.encode(dataclasses.replace(msg, sent_at_us=self.clock() if now is None else now))

    def _refused(self, msg, why: str) -> list[Publish]:
        self.stats.refused += 1
        self._logs.info("refused", "recorded %s of tick %d not served: %s", type(msg).__name__, msg.tick, why)
        return []
