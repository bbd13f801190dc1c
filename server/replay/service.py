"""``flatcloud replay``: a recording served as a daemon that viewers cannot tell from a live one.

The I/O shell around the :class:`~flatcloud.server.replay.feeder.Feeder`: it reads the recording at the scene's
rate (times ``speed``), in a worker thread (the atlas codec's smoothing), and hands each tick's messages to the
relay's pure core (:class:`~flatcloud.server.fanout.relay_core.RelayCore`), whose rings and senders serve the
viewers the same protocol, hashes and budgets as the daemon; no OpenCL, no NATS.  Late joiners get the latest
seek point's keyframe and the deltas after it.  At the end of a segment (one epoch of the recorded origin) the
next one starts a new epoch; at the end of the recording it starts over with ``loop`` (a new epoch: viewers
resync with a keyframe, as after an origin restart), else it holds the last tick.  A WeatherChange is refused:
a recording is read-only.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

from websockets.asyncio.server import ServerConnection

from flatcloud.proto import messages
from flatcloud.proto.limits import MAX_PER_IP, MAX_VIEWERS
from flatcloud.recording.format import RecordingError, open_recording
from flatcloud.server.fanout.relay import RelayConnection, RelayService
from flatcloud.server.fanout.ring import RING_TICKS
from flatcloud.server.replay.feeder import Feeder, Publish
from flatcloud.server.serve.access import Tokens
from flatcloud.server.serve.connection import close_viewers, listen, peer_address, serve_counted
from flatcloud.server.serve.ops import OpsServer, viewer_families

log = logging.getLogger("flatcloud.replay")

WEATHER = "replay"


class ReplayService(RelayService):
    """Serve the recording ``path`` at ``ws://host:port`` from tick ``from_tick`` (default its first)."""

    def __init__(self, path: str | Path, host: str = "127.0.0.1", port: int = 8765, *, speed: float = 1.0, loop: bool = False,
                 from_tick: int | None = None, tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS,
                 max_per_ip: int = MAX_PER_IP, ssl=None, zstd_level: int = 1) -> None:
        self.path, self.speed, self.loop, self.from_tick = str(path), speed, loop, from_tick
        self.reader = open_recording(path)
        try:
            self.feeder = Feeder(self.reader, WEATHER, zstd_level=zstd_level)
            self.feeder.point_for(from_tick)           # a tick the recording lacks is refused before anything starts
        except BaseException:
            self.reader.close()
            raise
        points = self.feeder.seek_points
        gap = max((b.tick - a.tick for a, b in zip(points, points[1:]) if a.segment == b.segment), default=0)
        # joiners start at the latest seek point: the ring holds every delta after it
        super().__init__(None, WEATHER, host, port, tokens=tokens, max_viewers=max_viewers, max_per_ip=max_per_ip, ssl=ssl,
                         ring_ticks=max(RING_TICKS, gap + 2))
        self.nats_connected = False
        self.ended = False
        self.paused = False
        self._seek_to: int | None = None               # an admin's seek, carried out by the playing task
        self._woken = asyncio.Event()
        self.loops = 0
        self._epoch = 0
        self._task: asyncio.Task | None = None

    # -- life cycle ------------------------------------------------------------------------
    async def start(self) -> None:
        await self._begin(self.from_tick)
        self._server = await listen(self._handler, self.host, self.port, self.ssl, page_stats=self.stats)
        self.port = self._server.sockets[0].getsockname()[1]
        self._task = asyncio.create_task(self._play(), name="flatcloud-replay")
        first, last = self.feeder.ticks()[0]
        log.info("replaying %s (%s codec, ticks %d..%d) from tick %d at %gx on %s", self.path, self.feeder.reader.info.codec,
                 first, last, self.newest or 0, self.speed, self.url)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        await close_viewers(self.viewers, self._server, "server is shutting down")
        self._server = None
        self.reader.close()
        self.finished.set()

    # -- the recording's clock ---------------------------------------------------------------
    def _new_epoch(self) -> int:
        self._epoch = max(self._epoch + 1, int(time.time() * 1e6))
        return self._epoch

    def _publish(self, items: list[Publish]) -> None:
        for p in items:
            self.deliver(p.subject, p.headers, p.data)

    async def _begin(self, tick: int | None, segment: int | None = None) -> None:
        """A new epoch at ``tick`` (or the start of ``segment``): the viewers of the last one are closed and resync."""
        items = await asyncio.to_thread(self.feeder.start, self._new_epoch(), tick, segment)
        self._publish(items)
        self.ended = False

    async def _play(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            if self.paused or self._seek_to is not None:
                while self.paused and self._seek_to is None:
                    self._woken.clear()
                    await self._woken.wait()
                if self._seek_to is not None:
                    target, self._seek_to = self._seek_to, None
                    log.info("an admin's seek to tick %d: a new epoch", target)
                    await self._begin(target)
                deadline = loop.time()
                continue
            tick = self.feeder.tick
            try:
                items = await asyncio.to_thread(self.feeder.next)
            except RecordingError as exc:           # a damaged chunk further on: hold the last good tick, say why
                self.failure, self.ended = str(exc), True
                log.error("the recording cannot be read on after tick %s: %s; holding that tick", tick, exc)
                return
            except Exception as exc:                # never die silently: say why, hold the last tick, /healthz fails
                self.failure, self.ended = f"replay failed after tick {tick}: {type(exc).__name__}: {exc}", True
                log.exception("%s; holding that tick", self.failure)
                return
            self._publish(items)
            if self.feeder.ended:
                nxt = self.feeder.segment + 1
                if nxt < len(self.feeder.segments) and any(p.segment == nxt for p in self.feeder.seek_points):
                    log.info("the recording's origin restarted after tick %s: a new epoch", tick)
                    await self._begin(None, nxt)
                elif self.loop:
                    self.loops += 1
                    log.info("end of the recording at tick %s: starting over (loop %d)", tick, self.loops)
                    await self._begin(None)
                else:
                    self.ended = True
                    log.info("end of the recording at tick %s: holding it (--loop starts over)", tick)
                    while self._seek_to is None:          # an admin's seek starts it again
                        self._woken.clear()
                        await self._woken.wait()
                deadline = loop.time()
                continue
            hz = self.summary().tick_hz if self.ready else 20.0
            steps = max(1, (self.feeder.tick or 0) - (tick or 0)) if tick is not None else 1
            deadline += steps / (hz * self.speed)
            delay = deadline - loop.time()
            if delay < 0:
                deadline = loop.time()                  # late: never burst to catch up
            else:
                await asyncio.sleep(delay)

    def control(self, action: messages.ReplayAction, tick: int) -> tuple[bool, str, int]:
        """An admin's ReplayControl: (ok, why not, the tick the replay is at or starts again from)."""
        if action is messages.ReplayAction.PAUSE:
            self.paused = True
        elif action is messages.ReplayAction.RESUME:
            self.paused = False
        else:
            try:
                self.feeder.point_for(tick)
            except RecordingError as exc:
                return False, str(exc).split(": ", 1)[-1], self.newest or 0
            self._seek_to, self.paused = tick, False
        self._woken.set()
        return True, "", tick if action is messages.ReplayAction.SEEK else self.newest or 0

    def _recover(self, again: bool = False) -> None:
        """Nothing to read back: the feeder publishes the recording in order, and a recording has no outage."""

    # -- viewers -----------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        await serve_counted(ReplayConnection(self, ws, peer_address(ws)))


class ReplayConnection(RelayConnection):
    """A relay's viewer connection: the recording's frames as its rings hold them; weather changes refused; pause, resume
    and seek under an admin token."""

    def _replay_control(self, req: messages.ReplayControl) -> messages.ChangeResult:
        replay = self.relay
        assert isinstance(replay, ReplayService)
        name = self.viewer.name if self.viewer is not None else "?"
        if replay.tokens is None or not replay.tokens.admin:
            replay.stats.reject("control_disabled")
            return messages.ChangeResult(req.request_id, False, "replay control is disabled (no admin tokens configured)")
        if not replay.tokens.may_change(req.admin_token):
            replay.stats.reject("wrong_admin_token")
            return messages.ChangeResult(req.request_id, False, "wrong admin token")
        ok, why, tick = replay.control(req.action, req.tick)
        self.logs.info("control", "replay %s from %r%s", req.action.name.lower(), name, "" if ok else f" refused: {why}")
        return messages.ChangeResult(req.request_id, ok, why, -1, tick)

    def _weather_change(self, req: messages.WeatherChange) -> messages.ChangeResult:
        self.relay.stats.reject("change_at_replay")
        name = self.viewer.name if self.viewer is not None else "?"
        self.logs.info("change refused", "weather change %d from %r refused: a replay", req.request_id, name)
        return messages.ChangeResult(req.request_id, False, "this server replays a recording, which is read-only: weather changes "
                                                            "go to a live origin (flatcloud serve)")


class ReplayCollector:
    """/metrics of a replay: the viewers' figures (as the daemon's) and the recording's."""

    def __init__(self, replay: ReplayService) -> None:
        self.replay = replay

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        r, st, fs = self.replay, self.replay.stats, self.replay.feeder.stats
        yield GaugeMetricFamily("flatcloud_viewers", "Viewers connected", value=len(r.viewers))
        yield GaugeMetricFamily("flatcloud_tick", "Newest tick served", value=r.newest or 0)
        yield GaugeMetricFamily("flatcloud_replay_ended", "1 once the recording ended (holding its last tick)", value=int(r.ended))
        yield GaugeMetricFamily("flatcloud_replay_paused", "1 while an admin holds the replay", value=int(r.paused))
        yield CounterMetricFamily("flatcloud_replay_loops", "Times the recording started over", value=r.loops)
        yield CounterMetricFamily("flatcloud_replay_frames_read", "Recorded frames read", value=fs.frames)
        yield CounterMetricFamily("flatcloud_replay_atlas_frames_encoded", "Atlas frames encoded (once each, for every viewer)",
                                  value=fs.atlas_frames)
        yield CounterMetricFamily("flatcloud_replay_frames_refused", "Recorded frames that did not apply (not served)", value=fs.refused)
        yield from viewer_families(st, r.viewers)


class ReplayOps(OpsServer):
    """/healthz and /metrics for a replay: healthy while it serves a tick (an ended recording holds its last)."""

    def __init__(self, replay: ReplayService, host: str, port: int) -> None:
        from prometheus_client import CollectorRegistry

        super().__init__(replay, host, port)
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(ReplayCollector(replay))

    def healthy(self) -> tuple[bool, str]:
        r = self.service
        if r.failure is not None:
            return False, f"failed: {r.failure}"
        if not r.ready:
            return False, "no tick of the recording served yet"
        state = "paused" if r.paused else "ended, holding" if r.ended else "replaying"
        return True, f"ok {state} tick {r.newest} epoch {r.epoch} viewers {len(r.viewers)} ({Path(r.path).name} at {r.speed:g}x)"
