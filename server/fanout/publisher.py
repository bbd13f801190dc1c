"""The origin's side of the fan-out: each tick's encoded frames, published once to NATS JetStream.

Theory of operation
-------------------
``serve --nats URL`` adds a :class:`FramePublisher` to the service's
``frame_sinks``.  The tick thread calls it once per tick, after the encoder
has encoded the tick's delta; it takes frames the encoder already holds
(``frame_for(previous tick)`` is the tick's shared delta, cached), plus the
tick's keyframe every ``keyframe_every`` ticks, and hands them to one asyncio
task that publishes them.  What the origin spends is therefore one publish
per frame per tick whatever the number of relays or viewers: relays
subscribe to NATS, not to the origin.

Subjects and the stream (one stream per weather, ``FLATCLOUD_<WEATHER>``)::

    flatcloud.<weather>.meta                 SceneUpdate(tick, summary) bytes: the Welcome's scene; header epoch
    flatcloud.<weather>.<codec>.key          the newest keyframe (a last value)
    flatcloud.<weather>.<codec>.delta.<T>    the delta T-1 -> T (short retention)
    flatcloud.<weather>.cells.meta           SceneUpdate(tick, summary with the cell settings): what cell viewers are told

The stream keeps one message per subject (``max_msgs_per_subject=1``), so the
``key`` and ``meta`` subjects are last values, and everything for
``retention_s`` seconds (``max_age``), so deltas age out; the keyframe and
the meta are republished every ``keyframe_every`` ticks, well inside that.
Every message carries the headers ``Flatcloud-Epoch``, ``Flatcloud-Tick``,
``Flatcloud-Weather`` and (deltas) ``Flatcloud-Base``, so a relay routes
frames without decoding their payloads, and with ``--nats-signing-key`` the
origin's Ed25519 signature over them and the payload,
``Flatcloud-Signature`` (server/fanout/signing.py).

Frames and weathers are paired explicitly: ``Flatcloud-Weather`` is the first
tick of the weather in force at the message's tick (``service.scene_at``),
and a meta is ``SceneUpdate(that first tick, summary)``, the same bytes
whether it announces a change or is republished with a keyframe.  A relay
serves a frame only after the meta whose tick the frame names (see
server/fanout/relay.py), so a meta whose publish failed (or that was dropped while
NATS was behind) cannot pair the frames of its tick with the weather
before: the failure forces a keyframe, and with it the meta again, at the
next tick, and until then the relay holds those frames back.

``<codec>`` is ``atlas`` (the DeltaEncoder's frames) and, when the origin
offers the cell codec for its scene, ``cells`` (the CellEncoder's frames):
:attr:`FramePublisher.codecs` maps a codec to the object that has
``frame_for(baseline)``; its subject token is ``nats_stream.CODEC_TOKENS``.  While it publishes, the origin keeps its cell
encoder running as if a cell viewer were connected
(``WeatherService.publish_cells``), so each tick's cell step is encoded once
whether the viewers are the origin's or the relays'.

A meta (both flavours, ``meta`` then ``cells.meta``) goes out with every
keyframe and at every weather change, before the frames of its tick; its
``SceneUpdate.tick`` is then the first tick of the new weather, which a
cell viewer must be told before the frame of that tick (proto/README.md
"Cell codec stream").  A cell keyframe the cell encoder cannot make yet (its
ring does not hold the smoothing window: just after a start or a resume) is
tried again every tick until one is published.

Nothing here waits on NATS in the tick thread.  The hand-off queue is
bounded: when NATS is slow or gone, the oldest unpublished frames are dropped
and the next tick publishes a keyframe, so relays (which only chain a delta
onto the tick it starts from) wait for that keyframe and never forward a
frame that does not apply.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from flatcloud.core.errors import BadInput
from flatcloud.proto import messages
from flatcloud.server.fanout.nats_stream import (
    CODEC_TOKENS, DEFAULT_WEATHER, H_BASE, H_EPOCH, H_TICK, H_WEATHER, RECONNECT_WAIT_S, NatsOptions, check_weather, connect, ensure_stream,
    stream_name, subject,
)

log = logging.getLogger("flatcloud.server")

DEFAULT_KEYFRAME_EVERY = 10
DEFAULT_RETENTION_S = 30.0
MAX_PENDING = 64                 # frames waiting for NATS before the oldest are dropped
PUBLISH_TIMEOUT_S = 2.0
@dataclass
class PublisherStats:
    published: int = 0
    bytes: int = 0
    keyframes: int = 0
    dropped: int = 0
    codec_bytes: dict = field(default_factory=dict)      # codec -> bytes published (its meta included; "meta" is atlas's)
    failures: int = 0
    last_error: str | None = None
    per_tick_bytes: deque = field(default_factory=lambda: deque(maxlen=1024))


class FramePublisher:
    """A frame sink of :class:`~flatcloud.server.serve.service.WeatherService`: ``sink(tick, changed_scene)`` in the tick thread."""

    def __init__(self, service, opts: NatsOptions, weather: str = DEFAULT_WEATHER, keyframe_every: int = DEFAULT_KEYFRAME_EVERY,
                 retention_s: float = DEFAULT_RETENTION_S, signer=None) -> None:
        if keyframe_every < 1:
            raise BadInput("the keyframe interval must be at least 1 tick")
        self.service, self.opts, self.weather = service, opts, check_weather(weather)
        self.signer = signer                 # a server/fanout/signing.py Signer: relays with the public key accept only our messages
        self.keyframe_every, self.retention_s = keyframe_every, retention_s
        #: codec -> a callable giving the object with ``frame_for(baseline)`` (the encoder exists only once started)
        #: (None: not offered; the cell encoder exists only when the origin offers the cell codec for its scene)
        self.codecs: dict[messages.Codec, Callable[[], Any]] = {messages.Codec.ATLAS: lambda: service.encoder,
                                                                messages.Codec.CELLS: lambda: getattr(service, "cells", None)}
        self._key_missing: set[messages.Codec] = set()       # codecs whose keyframe is still to publish
        self.stats = PublisherStats()
        self._pending: deque = deque()
        self._force_key = True
        self._wake = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None
        self._nc: Any = None
        self._js: Any = None
        self._stream_ok = False

    # -- life cycle (in the event loop) ------------------------------------------
    async def start(self) -> None:
        """Connect, make the stream, publish the current tick's meta and keyframe; then the tick thread feeds us."""
        from nats.errors import Error as NatsError

        self._loop = asyncio.get_running_loop()

        async def reconnected() -> None:
            log.info("NATS: publisher reconnected; the next tick publishes a keyframe")
            self._stream_ok = False
            self._force_key = True

        try:
            self._nc = await connect(self.opts, f"flatcloud-origin-{self.weather}", reconnected_cb=reconnected)
        except (OSError, NatsError, asyncio.TimeoutError) as exc:
            from flatcloud.core.errors import Unreachable

            raise Unreachable(f"cannot reach NATS at {','.join(self.opts.servers)}: {exc or type(exc).__name__}") from None
        self._js = self._nc.jetstream(timeout=PUBLISH_TIMEOUT_S)
        await ensure_stream(self._js, self.weather, self.retention_s)
        self._stream_ok = True
        if self._cells_offered():            # the cell encoder runs from now on, as if a cell viewer were connected
            self.service.publish_cells = True
            await asyncio.to_thread(self.service.prime_cells)
        self._take(self.service.tick, None, force_key=True)
        self._task = asyncio.create_task(self._run(), name="flatcloud-publish")
        log.info("publishing weather %r to NATS %s (stream %s, keyframe every %d ticks)", self.weather, ",".join(self.opts.servers),
                 stream_name(self.weather), self.keyframe_every)

    def _cells_offered(self) -> bool:
        return messages.Codec.CELLS in self.codecs and self.codecs[messages.Codec.CELLS]() is not None

    async def stop(self) -> None:
        self.service.publish_cells = False
        if self._task is not None:
            deadline = asyncio.get_running_loop().time() + 2.0
            while self._pending and asyncio.get_running_loop().time() < deadline:
                await asyncio.sleep(0.01)          # the last tick's frames go out first
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        if self._nc is not None:
            try:
                await self._nc.close()
            except Exception:                       # closing a client whose server is gone
                pass
            self._nc = None

    # -- the tick thread ------------------------------------------------------------
    def __call__(self, tick: int, changed) -> None:
        """Called by the tick loop once per tick after encoding (in the tick thread); never blocks on NATS."""
        self._take(tick, changed)

    def _take(self, tick: int, changed, force_key: bool = False) -> None:
        svc = self.service
        # (the codec's subject token or "meta", subject parts, tick, base, bytes, first tick of the weather in force at tick)
        items: list[tuple[str, tuple[str | int, ...], int, int | None, bytes, int]] = []
        key = force_key or self._force_key or changed is not None or tick % self.keyframe_every == 0
        self._force_key = False
        weather_tick, scene = svc.scene_at(tick)          # the step tick - 1 -> tick used it (service._advance)
        if key or changed is not None:
            items.append(("meta", ("meta",), tick, None, messages.encode(messages.SceneUpdate(weather_tick, svc.summary(scene))), weather_tick))
            if self._cells_offered():
                items.append(("cells", ("cells", "meta"), tick, None,
                              messages.encode(messages.SceneUpdate(weather_tick, svc.summary(scene, cells=True))), weather_tick))
        for codec, encoder_of in self.codecs.items():
            token = CODEC_TOKENS[codec]
            encoder = encoder_of()
            if encoder is None:
                continue
            delta = encoder.frame_for(tick - 1)        # the tick's shared delta (cached by the encoder)
            if delta is not None and delta.base_tick is not None and delta.tick == tick:
                items.append((token, (token, "delta", tick), tick, delta.base_tick, delta.data, weather_tick))
            if key or codec in self._key_missing:
                frame = encoder.frame_for(None)
                if frame is not None and frame.tick == tick:
                    items.append((token, (token, "key"), tick, None, frame.data, weather_tick))
                    self._key_missing.discard(codec)
                else:                                   # not ready (the cell ring lacks the window): next tick
                    self._key_missing.add(codec)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._enqueue, items)

    def _enqueue(self, items: list) -> None:
        self._pending.extend(items)
        dropped = 0
        while len(self._pending) > MAX_PENDING:
            self._pending.popleft()
            dropped += 1
        if dropped:
            self.stats.dropped += dropped
            self._force_key = True            # relays saw a gap: give them a keyframe next tick
            log.warning("NATS is behind: dropped %d frames; the next tick publishes a keyframe", dropped)
        self._wake.set()

    # -- the publishing task -------------------------------------------------------
    async def _run(self) -> None:
        from nats.errors import Error as NatsError

        epoch = str(self.service.epoch)
        while True:
            await self._wake.wait()
            self._wake.clear()
            tick_bytes: dict[int, int] = {}
            while self._pending:
                kind, parts, tick, base, data, weather_tick = self._pending[0]
                subj = subject(self.weather, *parts)
                headers = {H_EPOCH: epoch, H_TICK: str(tick), H_WEATHER: str(weather_tick)}
                if base is not None:
                    headers[H_BASE] = str(base)
                if self.signer is not None:
                    headers = self.signer.headers(subj, headers, data)
                try:
                    if not self._stream_ok:
                        await ensure_stream(self._js, self.weather, self.retention_s)
                        self._stream_ok = True
                    await self._js.publish(subj, data, headers=headers)
                except (NatsError, OSError, asyncio.TimeoutError) as exc:
                    self.stats.failures += 1
                    self.stats.last_error = f"{type(exc).__name__}: {exc}"
                    if self._pending and self._pending[0][4] is data:
                        self._pending.popleft()
                        self.stats.dropped += 1
                    self._force_key = True
                    self._stream_ok = False
                    log.warning("NATS publish of %s failed (%s); a keyframe follows once NATS is back", subj, self.stats.last_error)
                    await asyncio.sleep(RECONNECT_WAIT_S)
                    continue
                if self._pending and self._pending[0][4] is data:
                    self._pending.popleft()
                self.stats.last_error = None
                self.stats.published += 1
                self.stats.bytes += len(data)
                tick_bytes[tick] = tick_bytes.get(tick, 0) + len(data)
                codec = "atlas" if kind == "meta" else kind
                self.stats.codec_bytes[codec] = self.stats.codec_bytes.get(codec, 0) + len(data)
                if parts[-1] == "key":
                    self.stats.keyframes += 1
            self.stats.per_tick_bytes.extend(tick_bytes.values())
