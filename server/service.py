"""The weather service: one simulation, streamed to every connected viewer.

Theory of operation
-------------------
:class:`WeatherService` owns the life cycle (``start``/``stop``, resuming
from and writing checkpoints), the tick loop and the embedding API.

One asyncio task ticks at the scene's rate.  Each tick runs in a worker
thread (the OpenCL pipeline and the encoder release the GIL): apply the
pending weather change, step the automaton, read the atlas, push it to the
:class:`~flatcloud.server.encoder.DeltaEncoder`, which encodes the tick's
delta once.  Then every viewer's sender is woken; what a viewer is sent,
and when, is its connection's business (``connection.py``: one
:class:`~flatcloud.server.connection.ViewerConnection` per WebSocket, each
viewer with a latest-only mailbox), so the tick loop never waits for one.

Weather changes, from the embedding API or from an admin's WeatherChange,
go through one table (``changes.py``) that validates the new scene against
the newest one (queued or running); the newest valid scene is queued and
the tick thread takes it at the next tick.

Embedding: ``async with WeatherService(scene) as svc: ...`` inside a game
backend; :meth:`density_at` samples the current density for gameplay
(``sampling.py``) and the ``set_*``/``*_ellipsoid`` methods change the
weather at run time (applied at the next tick; viewers see them through the
same stream).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve

from flatcloud.proto import limits
from flatcloud.proto import messages as m
from flatcloud.proto.cell_stream import StepRule, settings_of
from flatcloud.proto.limits import (
    CLOSE_TIMEOUT_S, HANDSHAKE_TIMEOUT_S, MAX_PER_IP, MAX_VIEWERS, PING_INTERVAL_S, PING_TIMEOUT_S,
    SHUTDOWN_DRAIN_S, WRITE_LIMIT_BYTES,
)
from flatcloud.server import changes
from flatcloud.server.access import Tokens
from flatcloud.server.cell_encoder import CellEncoder
from flatcloud.server.checkpoint import CheckpointError, CheckpointWriter
from flatcloud.server.connection import BudgetedConnection, Viewer, ViewerConnection, close_viewers
from flatcloud.server.encoder import DeltaEncoder
from flatcloud.server.page import PageServer
from flatcloud.server.pipeline import Pipeline
from flatcloud.server.sampling import trilinear
from flatcloud.server.scene import Effect, Scene
from flatcloud.server.stats import ServiceStats

log = logging.getLogger("flatcloud.server")

#: Codecs a service offers unless told otherwise (``serve --codecs``).
CODECS = (m.Codec.CELLS, m.Codec.ATLAS)
#: Weather changes remembered for the viewers that have not been told yet (one at most per tick).
SCENE_TIMELINE = 256


def cells_refusal(scene: Scene) -> str | None:
    """Why the cell codec cannot serve ``scene`` exactly, or None.

    The viewer runs the same integer smoothing (proto/smoothing.py) on 32-bit sums; every setting
    the scene format accepts keeps them below 2³² (server/scene.py), so a loaded scene always
    passes.  A scene built in code past those bounds is served with the atlas codec only.
    """
    sm = scene.smoothing
    if not (0 <= sm.radius <= limits.MAX_SMOOTHING_RADIUS and 1 <= sm.frames <= limits.MAX_SMOOTHING_FRAMES
            and 1 <= sm.spread <= limits.MAX_SMOOTHING_SPREAD):
        return f"smoothing {sm} outside the scene format's bounds"
    if sm.total_weight() * sm.spread >= limits.MAX_SMOOTHING_WEIGHT:
        return f"smoothing {sm} sums weights over the 32-bit limit"
    if not 1 <= len(scene.wind) <= scene.nz or any(abs(v) > scene.nx for v in scene.wind):
        return f"wind {list(scene.wind)} outside the scene format's bounds"
    return None


def step_rule(scene: Scene) -> StepRule:
    """What a cell-codec viewer follows of ``scene`` (the same object its SceneSummary describes)."""
    return StepRule(scene.smoothing if scene.wants(Effect.SMOOTHING) else None,
                    tuple(scene.wind) if scene.wants(Effect.WIND) else None, scene.nz)


class WeatherService:
    """Simulate ``scene`` and stream it over WebSocket at ``ws://host:port``."""

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8765, *, zstd_level: int = 1,
                 token: str | None = None, tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS,
                 max_per_ip: int = MAX_PER_IP, ssl=None, light: m.Light | None = None,
                 max_ticks: int | None = None, runtime=None, checkpoint_dir: str | None = None,
                 checkpoint_every: int = 100, checkpoint_key: bytes | None = None, scene_was_given: bool = True,
                 codecs=CODECS, wait_viewers: int = 0, wait_timeout_s: float = 30.0, fresh: bool = False) -> None:
        self.scene = scene
        self.codecs = tuple(m.Codec(c) for c in codecs)   # offered; the cell codec only for scenes it serves exactly
        if not self.codecs or not set(self.codecs) <= {m.Codec.CELLS, m.Codec.ATLAS}:
            raise ValueError(f"codecs must be a non-empty list of {m.Codec.CELLS.name}, {m.Codec.ATLAS.name}")
        self.wait_viewers, self.wait_timeout_s = wait_viewers, wait_timeout_s   # start ticking once that many are welcomed
        self.cells: CellEncoder | None = None
        self.cell_viewers = 0                          # welcomed viewers of the cell codec (the tick thread reads it)
        self.publish_cells = False                     # serve --nats: the cell encoder runs for the relays too
        self._scenes: deque[tuple[int, Scene]] = deque(maxlen=SCENE_TIMELINE)   # (first tick, scene) of each weather
        self._restart_tick: int | None = None          # last smoothing-history restart (None: unknown, after a resume)
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_key = checkpoint_key
        self.scene_was_given = scene_was_given   # False: the built-in default; a checkpoint's scene wins
        self.fresh = fresh                       # start over beside checkpoints that are all invalid (serve --fresh)
        self._checkpoints: CheckpointWriter | None = None
        self.failure: str | None = None            # why the tick loop stopped, if it failed (the daemon exits 1)
        self.drain_deadline: float | None = None   # set by stop(): when connections still open are cut
        self.checkpoint_error: str | None = None   # the last checkpoint failure, until one is written again
        self.checkpoint_every = checkpoint_every
        self.host, self.port = host, port
        self.tokens = tokens if tokens is not None else (Tokens.of(viewer=[token]) if token is not None else None)
        self.max_viewers = max_viewers
        self.max_per_ip = max_per_ip
        self.ssl = ssl
        self._per_ip: dict[str, int] = {}
        self.light = light or m.Light()
        self.max_ticks = max_ticks
        self.zstd_level = zstd_level
        self._runtime = runtime
        self.epoch = int(time.time() * 1e6)
        self.viewers: set[Viewer] = set()
        self.stats = ServiceStats()
        self._lock = threading.Lock()                  # the pipeline: tick thread vs density reads
        self._pending_scene: Scene | None = None
        #: The scene the next change builds on: ``self.scene`` with every queued change.  The tick thread takes
        #: ``_pending_scene`` a moment before it sets ``self.scene``; a change based on ``self.scene`` in between
        #: would undo the one just taken.
        self._queued_scene: Scene = scene
        self._pending_lock = threading.Lock()          # the loop queues changes, the tick thread takes them
        self._ellipsoids = changes.EllipsoidIds(scene.ellipsoids)   # the API's ids; changed with the pending scene
        self._density: tuple[int, np.ndarray] | None = None
        self._server: Server | None = None
        self._tick_task: asyncio.Task | None = None
        self.finished = asyncio.Event()                # set when max_ticks were run or stop() was called
        #: Called in the tick thread once per tick, after encoding, as ``sink(tick, changed_scene_or_None)``
        #: (e.g. server/publisher.py's FramePublisher); a sink must not block.
        self.frame_sinks: list = []

    # -- life cycle -----------------------------------------------------------
    async def start(self) -> None:
        try:
            await self._start()
        except BaseException:
            if self._checkpoints is not None:     # a failed start gives the checkpoint directory back
                self._checkpoints.close()
            raise

    async def _start(self) -> None:
        resumed = None
        if self.checkpoint_dir:      # the lock is held until stop(); another scene than the checkpoints' is refused
            self._checkpoints = CheckpointWriter(self.checkpoint_dir, self.checkpoint_key)
            resumed = await asyncio.to_thread(self._checkpoints.resume_point, self.scene, self.scene_was_given, self.fresh)
        if self._checkpoints is not None:     # epochs grow across restarts whatever the clock does
            self.epoch = await asyncio.to_thread(self._checkpoints.next_epoch, self.epoch, resumed)
        if resumed is not None:
            self.scene = self._queued_scene = resumed.scene
            self._ellipsoids = changes.EllipsoidIds(self.scene.ellipsoids)
        self.pipeline = await asyncio.to_thread(Pipeline, self.scene, None, self._runtime)
        if resumed is not None:
            await asyncio.to_thread(self.pipeline.restore, resumed.snapshot)
            log.info("resumed from %s at tick %d (epoch %d)", resumed.path, resumed.tick, self.epoch)
        self.encoder = DeltaEncoder(self.scene.layout, self.zstd_level)
        atlas = await asyncio.to_thread(self.pipeline.atlas)
        self.encoder.push(self.pipeline.tick, atlas)
        self._scenes.append((self.pipeline.tick, self.scene))
        self._restart_tick = None if resumed is not None else self.pipeline.tick
        refusal = cells_refusal(self.scene)
        if m.Codec.CELLS in self.codecs and refusal is not None:
            log.info("cell codec off for this scene (%s): every viewer gets the atlas codec", refusal)
            self.codecs = tuple(c for c in self.codecs if c is not m.Codec.CELLS) or (m.Codec.ATLAS,)
        if m.Codec.CELLS in self.codecs:      # its ring grows to whatever window the smoothing of the day needs
            self.cells = CellEncoder(self.scene.shape, atlas.nbytes, self.zstd_level)
        self._server = server = await serve(self._handler, self.host, self.port, compression=None, max_size=limits.MAX_CLIENT_FRAME_BYTES,
                                   ping_interval=PING_INTERVAL_S, ping_timeout=PING_TIMEOUT_S, write_limit=WRITE_LIMIT_BYTES,
                                   open_timeout=HANDSHAKE_TIMEOUT_S, close_timeout=CLOSE_TIMEOUT_S, ssl=self.ssl,
                                   create_connection=BudgetedConnection, process_request=PageServer(stats=self.stats))   # GET /: the page
        self.port = server.sockets[0].getsockname()[1]   # port 0 picks a free one
        self._tick_task = asyncio.create_task(self._tick_loop(), name="flatcloud-tick")
        log.info("serving %s on %s (%dx%dx%d, %.3g Hz, effects %s)", self.scene.source, self.url, *self.scene.size,
                 self.scene.tick_hz, ",".join(sorted(e.value for e in self.scene.effects)))

    async def stop(self) -> None:
        """Tell every viewer, stop ticking and close the listener."""
        if self._tick_task is not None:
            self._tick_task.cancel()
            await asyncio.gather(self._tick_task, return_exceptions=True)
            self._tick_task = None
        self.drain_deadline = deadline = time.monotonic() + SHUTDOWN_DRAIN_S   # one bound for every viewer's last frames
        while any(v.baseline != self.newest_for(v.codec) for v in self.viewers) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)          # let viewers receive the last tick first
        server, self._server = self._server, None
        await close_viewers(self.viewers, server, "server is shutting down", deadline)
        if server is not None:
            if self.checkpoint_dir and self.failure is None:
                path = await asyncio.to_thread(self._try_checkpoint, True)
                if path is not None:
                    log.info("checkpoint on shutdown: %s", path)
                else:                          # the daemon exits 1: the operator must know ticks were lost
                    self.failure = f"the final {self.checkpoint_error}"
            log.info("stopped at tick %d", self.tick)
        if self._checkpoints is not None:
            self._checkpoints.close()
        self.finished.set()

    def _try_checkpoint(self, final: bool = False):
        """Write a checkpoint; a failure is logged, counted and shown on /healthz, and the next one tries again
        (the final one, at shutdown, has no next: :meth:`stop` makes it the service's failure)."""
        assert self._checkpoints is not None
        try:
            with self._lock:
                path = self._checkpoints.write(self.pipeline, self.epoch)
        except (CheckpointError, OSError) as exc:
            self.stats.checkpoint_failures += 1
            self.checkpoint_error = f"checkpoint at tick {self.tick} failed: {exc}"
            if not final:
                log.error("%s; the weather goes on, the next checkpoint tries again", self.checkpoint_error)
            return None
        if self.checkpoint_error is not None:
            log.info("checkpoint written again (%s) after %d failed", path, self.stats.checkpoint_failures)
            self.checkpoint_error = None
        return path

    async def __aenter__(self) -> "WeatherService":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    @property
    def url(self) -> str:
        return f"{'wss' if self.ssl else 'ws'}://{self.host}:{self.port}"

    @property
    def tick(self) -> int:
        newest = self.encoder.newest
        assert newest is not None, "start() pushes the first tick as soon as it makes the encoder"
        return newest

    # -- the tick -------------------------------------------------------------
    async def _wait_for_viewers(self) -> None:
        """Hold the first tick until ``wait_viewers`` viewers are streaming (or the timeout passes)."""
        deadline = time.monotonic() + self.wait_timeout_s
        while sum(v.baseline is not None for v in self.viewers) < self.wait_viewers:
            if time.monotonic() > deadline:
                log.info("waited %.3g s for %d viewers, %d came: ticking anyway", self.wait_timeout_s, self.wait_viewers,
                         sum(v.baseline is not None for v in self.viewers))
                return
            await asyncio.sleep(0.02)
        log.info("%d viewers streaming: ticking", self.wait_viewers)

    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        if self.wait_viewers:
            log.info("waiting for %d viewers before the first tick (at most %.3g s)", self.wait_viewers, self.wait_timeout_s)
            await self._wait_for_viewers()
        period = 1.0 / self.scene.tick_hz
        deadline = loop.time()
        while self.max_ticks is None or self.stats.ticks < self.max_ticks:
            deadline += period
            try:
                await asyncio.to_thread(self._advance)
            except Exception as exc:        # never die silently: say why, stop serving, let the daemon exit 1
                self.failure = f"tick {self.tick + 1} failed: {type(exc).__name__}: {exc}"
                log.exception("%s; the service stops", self.failure)
                break
            for v in list(self.viewers):    # each sender sends the weather's SceneUpdates before its next frame
                v.wake.set()
            delay = deadline - loop.time()
            if delay < 0:
                self.stats.overruns += 1
                deadline = loop.time()          # late: start the next period now, never burst to catch up
            else:
                await asyncio.sleep(delay)
        self.finished.set()

    def _advance(self) -> Scene | None:
        """One tick, in the worker thread.  Returns the new scene if the weather changed."""
        t0 = time.perf_counter()
        with self._pending_lock:
            changed, self._pending_scene = self._pending_scene, None
        cells = self.cells is not None and (self.cell_viewers > 0 or self.publish_cells)
        with self._lock:
            if changed is not None:
                old = self.scene
                self.pipeline.set_scene(changed)
                if (old.wants(Effect.SMOOTHING), old.smoothing) != (changed.wants(Effect.SMOOTHING), changed.smoothing):
                    self._restart_tick = self.pipeline.tick        # Pipeline.set_scene restarted the history here
                self.scene = changed
                log.info("weather changed at tick %d", self.pipeline.tick)
            self.pipeline.step()
            atlas = self.pipeline.atlas()
            tick = self.pipeline.tick
            plane = self.pipeline.cld_plane() if cells else None
            if changed is not None:
                with self._pending_lock:
                    self._scenes.append((tick, changed))       # the step tick - 1 -> tick used it: before any frame of tick
            sent = int(time.time() * 1e6)
            self.encoder.push(tick, atlas, sent)
            if self.cells is not None:                     # under the lock: _prime_cells pushes too
                if plane is not None:
                    self._push_cells(tick, plane, sent)
                elif self.cells.newest is not None:
                    self.cells.clear()
        for sink in self.frame_sinks:       # serve --nats: the publisher takes the tick's frames (server/publisher.py)
            sink(tick, changed)
        if self.checkpoint_dir and tick % self.checkpoint_every == 0:
            self._try_checkpoint()
        self.stats.record_tick(time.perf_counter() - t0)
        return changed

    def _push_cells(self, tick: int, plane: np.ndarray, sent: int) -> None:
        """The cell encoder's push of ``tick`` (the step into it used ``self.scene``); the caller holds ``_lock``."""
        scene = self.scene
        shifts = scene.wind_shifts(tick - 1) if scene.wants(Effect.WIND) else np.zeros(scene.nz, np.int32)
        cells, digest = self.cells, self.encoder.digest(tick)
        assert cells is not None and digest is not None, "callers push only with the cell encoder on and the tick's atlas held"
        cells.push(tick, plane, shifts, step_rule(scene), self._restart_tick, digest, sent)

    def _prime_cells(self) -> None:
        """Give the cell encoder the current tick's plane when it holds none (the first cell-codec viewer arrived):
        at the start, before any tick, the window is that plane alone, so a keyframe is ready at once."""
        if self.cells is None:
            return
        with self._lock:
            if self.cells.newest is None and self.encoder.digest(self.pipeline.tick) is not None:
                self._push_cells(self.pipeline.tick, self.pipeline.cld_plane(), int(time.time() * 1e6))

    # -- viewers --------------------------------------------------------------
    def summary(self, scene: Scene | None = None, cells: bool = False) -> m.SceneSummary:
        """The scene as the wire describes it; ``cells``: with what a cell-codec viewer needs (else v1's bytes)."""
        scene = scene or self.scene
        return m.SceneSummary(scene.layout, scene.tick_hz, tuple(sorted(e.value for e in scene.effects)), self.light,
                              scene.seed, scene.source, settings_of(scene.smoothing, scene.wind) if cells else None)

    def newest_for(self, codec: m.Codec) -> int | None:
        """The newest tick a viewer of ``codec`` can be brought to."""
        if codec is m.Codec.CELLS and self.cells is not None:
            return self.cells.newest
        return self.encoder.newest

    def scene_at(self, tick: int | None) -> tuple[int, Scene]:
        """(first tick, scene) of the weather in force at ``tick`` (the oldest remembered if None or older)."""
        with self._pending_lock:
            entries = list(self._scenes)
        if tick is None:
            return entries[0]
        held = [e for e in entries if e[0] <= tick]
        return held[-1] if held else entries[0]

    def scene_updates(self, after: int, upto: int) -> tuple[list[tuple[int, Scene]], bool]:
        """Weather changes with first tick in (after, upto], oldest first, and whether some were forgotten."""
        with self._pending_lock:
            entries = list(self._scenes)
        forgotten = len(entries) == self._scenes.maxlen and entries[0][0] > after
        return [e for e in entries if after < e[0] <= upto], forgotten

    async def _handler(self, ws: ServerConnection) -> None:
        """One WebSocket: counted against its IP address while its :class:`ViewerConnection` serves it."""
        ip = ws.remote_address[0] if ws.remote_address else "?"
        self._per_ip[ip] = self._per_ip.get(ip, 0) + 1
        try:
            await ViewerConnection(self, ws, ip).serve()
        finally:
            self._per_ip[ip] -= 1
            if not self._per_ip[ip]:
                del self._per_ip[ip]

    # -- embedding API ----------------------------------------------------------
    async def density_at(self, positions) -> np.ndarray:
        """Density in [0, 1] at world positions (N, 3) = (x, y, z) in cells (cell (i, j, k) centred at (i, j, k)).

        Trilinear; 0 outside the grid.  The density is computed at most once per tick, only when asked for.
        """
        pts = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        return await asyncio.to_thread(self._sample, pts)

    def _sample(self, pts: np.ndarray) -> np.ndarray:
        with self._lock:
            if self._density is None or self._density[0] != self.pipeline.tick:
                self._density = (self.pipeline.tick, self.pipeline.density())
            density = self._density[1]
        return trilinear(density, pts)

    def _queue_change(self, kind: str, arg) -> int:
        """Validate change ``kind`` (``changes.CHANGES``) against the newest scene and queue it for the next tick.

        Returns the new ellipsoid's id (-1 for other kinds); a refused change raises and queues nothing.
        """
        with self._pending_lock:
            self._pending_scene, new_id = changes.apply(kind, self._queued_scene, self._ellipsoids, arg)
            self._queued_scene = self._pending_scene
        return new_id

    def set_wind(self, speeds) -> None:
        """Wind speeds per layer (cells per tick along +x), from the next tick."""
        self._queue_change("wind", speeds)

    def set_smoothing(self, *, radius: int | None = None, frames: int | None = None, kernel: str | None = None,
                      spread: int | None = None) -> None:
        """Change the smoothing window from the next tick (any subset; checked as a scene file's would be).

        The smoothing history restarts at that tick, on the server and on every cell-codec viewer.
        """
        from dataclasses import replace

        from flatcloud.server.scene import SmoothingKernel, revalidated
        with self._pending_lock:
            base = self._queued_scene
            sm = base.smoothing
            new = replace(sm, radius=sm.radius if radius is None else int(radius), frames=sm.frames if frames is None else int(frames),
                          kernel=sm.kernel if kernel is None else SmoothingKernel(kernel), spread=sm.spread if spread is None else int(spread))
            self._pending_scene = self._queued_scene = revalidated(replace(base, smoothing=new), "change (smoothing)")

    def set_effects(self, effects) -> None:
        self._queue_change("effects", effects)

    def set_probabilities(self, *, p_ext: float | None = None, p_hum: float | None = None, p_act: float | None = None) -> None:
        self._queue_change("probabilities", {"p_ext": p_ext, "p_hum": p_hum, "p_act": p_act})

    def add_ellipsoid(self, center, radii, *, p_ext: float, p_hum: float, p_act: float) -> int:
        """Place a vapour source; returns its id for :meth:`move_ellipsoid` / :meth:`remove_ellipsoid`."""
        return self._queue_change("add_ellipsoid", {"center": center, "radii": radii, "p_ext": p_ext, "p_hum": p_hum, "p_act": p_act})

    def move_ellipsoid(self, key: int, center) -> None:
        self._queue_change("move_ellipsoid", {"id": key, "center": center})

    def remove_ellipsoid(self, key: int) -> None:
        self._queue_change("remove_ellipsoid", {"id": key})
