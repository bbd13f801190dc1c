"""The weather service: one simulation, streamed to every connected viewer.

Theory of operation
-------------------
:class:`WeatherService` owns the life cycle (``start``/``stop``, resuming
from and writing checkpoints), the tick loop and the embedding API.

One asyncio task ticks at the scene's rate.  Each tick runs in a worker
thread (the OpenCL pipeline and the encoder release the GIL): apply the
pending weather change, step the automaton, read the atlas, push it to the
pure :class:`~flatcloud.server.serve.core.ServingCore`, which encodes the
tick once per codec and keeps the weather timeline.  Then every viewer's
sender is woken; what a viewer is sent, and when, is its connection's
business (``weather_connection.py``: one connection per WebSocket, each
viewer with a latest-only mailbox, asking the core for its next frames), so
the tick loop never waits for one.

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

import numpy as np
from websockets.asyncio.server import Server, ServerConnection

from flatcloud.proto import messages
from flatcloud.proto.limits import MAX_PER_IP, MAX_VIEWERS, SHUTDOWN_DRAIN_S
from flatcloud.server.serve import changes
from flatcloud.server.serve.access import Tokens
from flatcloud.server.encode.cell_encoder import CellEncoder
from flatcloud.server.encode.encoder import DeltaEncoder
from flatcloud.server.serve.checkpoint import CheckpointError
from flatcloud.server.serve.checkpoint_writer import CheckpointWriter
from flatcloud.server.serve.connection import Viewer, close_viewers, listen, peer_address, serve_counted
from flatcloud.server.serve.core import CODECS, Send, ServingCore, describe
from flatcloud.server.serve.weather_connection import WeatherConnection
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.sim.sampling import trilinear
from flatcloud.server.sim.scene import Scene
from flatcloud.server.serve.stats import ServiceStats

log = logging.getLogger("flatcloud.server")

class WeatherService:
    """Simulate ``scene`` and stream it over WebSocket at ``ws://host:port``."""

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8765, *, zstd_level: int = 1,
                 token: str | None = None, tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS,
                 max_per_ip: int = MAX_PER_IP, ssl=None, light: messages.Light | None = None,
                 max_ticks: int | None = None, runtime=None, checkpoint_dir: str | None = None,
                 checkpoint_every: int = 100, checkpoint_key: bytes | None = None, scene_was_given: bool = True,
                 codecs=CODECS, wait_viewers: int = 0, wait_timeout_s: float = 30.0, fresh: bool = False) -> None:
        self._scene = scene                            # until start() makes the core (then the core's)
        self._codecs = tuple(messages.Codec(c) for c in codecs)   # offered; the cell codec only for scenes it serves exactly
        if not self._codecs or not set(self._codecs) <= {messages.Codec.CELLS, messages.Codec.ATLAS}:
            raise ValueError(f"codecs must be a non-empty list of {messages.Codec.CELLS.name}, {messages.Codec.ATLAS.name}")
        self.wait_viewers, self.wait_timeout_s = wait_viewers, wait_timeout_s   # start ticking once that many are welcomed
        self.core: ServingCore | None = None           # the encoders and the weather timeline (made by start())
        self.cell_viewers = 0                          # welcomed viewers of the cell codec (the tick thread reads it)
        self.publish_cells = False                     # serve --nats: the cell encoder runs for the relays too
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
        self.per_ip: dict[str, int] = {}
        self.light = light or messages.Light()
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
        #: (e.g. server/fanout/publisher.py's FramePublisher); a sink must not block.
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
            self._scene = self._queued_scene = resumed.scene
            self._ellipsoids = changes.EllipsoidIds(self.scene.ellipsoids)
        self.pipeline = await asyncio.to_thread(Pipeline, self.scene, None, self._runtime)
        if resumed is not None:
            await asyncio.to_thread(self.pipeline.restore, resumed.snapshot)
            log.info("resumed from %s at tick %d (epoch %d)", resumed.path, resumed.tick, self.epoch)
        atlas = await asyncio.to_thread(self.pipeline.atlas)
        self.core = ServingCore(self._scene, self.pipeline.tick, atlas, codecs=self._codecs, zstd_level=self.zstd_level,
                                light=self.light, restart_known=resumed is None)
        if self.core.refusal is not None:
            log.info("cell codec off for this scene (%s): every viewer gets the atlas codec", self.core.refusal)
        self._server = server = await listen(self._handler, self.host, self.port, self.ssl, page_stats=self.stats)   # GET /: the page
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

    # -- the core's view (before start(): the scene and codecs asked for) ----------------------
    def _core(self) -> ServingCore:
        assert self.core is not None, "the service is started"
        return self.core

    @property
    def scene(self) -> Scene:
        """The weather in force (the one the newest tick was stepped with)."""
        return self.core.scene if self.core is not None else self._scene

    @property
    def codecs(self) -> tuple[messages.Codec, ...]:
        return self.core.codecs if self.core is not None else self._codecs

    @property
    def encoder(self) -> DeltaEncoder:
        return self._core().encoder

    @property
    def cells(self) -> CellEncoder | None:
        return self.core.cells if self.core is not None else None

    @property
    def tick(self) -> int:
        return self._core().tick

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
        core = self._core()
        cells = core.cells is not None and (self.cell_viewers > 0 or self.publish_cells)
        with self._lock:                                   # under the lock: prime_cells pushes too
            if changed is not None:
                self.pipeline.set_scene(changed)
                log.info("weather changed at tick %d", self.pipeline.tick)
            self.pipeline.step()
            tick = self.pipeline.tick
            core.push(tick, self.pipeline.atlas(), self.pipeline.cld_plane() if cells else None, changed, int(time.time() * 1e6))
        for sink in self.frame_sinks:       # serve --nats: the publisher takes the tick's frames (server/fanout/publisher.py)
            sink(tick, changed)
        if self.checkpoint_dir and tick % self.checkpoint_every == 0:
            self._try_checkpoint()
        self.stats.record_tick(time.perf_counter() - t0)
        return changed

    def prime_cells(self) -> None:
        """Give the cell encoder the current tick's plane when it holds none (the first cell-codec viewer arrived):
        at the start, before any tick, the window is that plane alone, so a keyframe is ready at once."""
        core = self._core()
        with self._lock:
            if core.cells_idle and core.encoder.digest(self.pipeline.tick) is not None:
                core.push_cells(self.pipeline.tick, self.pipeline.cld_plane(), int(time.time() * 1e6))

    # -- viewers --------------------------------------------------------------
    def summary(self, scene: Scene | None = None, cells: bool = False) -> messages.SceneSummary:
        """The scene as the wire describes it; ``cells``: with what a cell-codec viewer needs (else v1's bytes)."""
        return describe(scene or self.scene, self.light, cells)

    def newest_for(self, codec: messages.Codec) -> int | None:
        """The newest tick a viewer of ``codec`` can be brought to."""
        return self._core().newest_for(codec)

    def scene_at(self, tick: int | None) -> tuple[int, Scene]:
        """(first tick, scene) of the weather in force at ``tick`` (the oldest remembered if None or older)."""
        return self._core().scene_at(tick)

    def next_send(self, codec: messages.Codec, baseline: int | None, told: int) -> Send | None:
        """What a viewer's sender sends next (:meth:`ServingCore.next_send`)."""
        return self._core().next_send(codec, baseline, told)

    async def _handler(self, ws: ServerConnection) -> None:
        """One WebSocket: counted against its IP address while its :class:`WeatherConnection` serves it."""
        await serve_counted(WeatherConnection(self, ws, peer_address(ws)))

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

    def queue_change(self, kind: str, arg) -> int:
        """Validate change ``kind`` (``changes.CHANGES``) against the newest scene and queue it for the next tick.

        Returns the new ellipsoid's id (-1 for other kinds); a refused change raises and queues nothing.
        """
        with self._pending_lock:
            self._pending_scene, new_id = changes.apply(kind, self._queued_scene, self._ellipsoids, arg)
            self._queued_scene = self._pending_scene
        return new_id

    def set_wind(self, speeds) -> None:
        """Wind speeds per layer (cells per tick along +x), from the next tick."""
        self.queue_change("wind", speeds)

    def set_smoothing(self, *, radius: int | None = None, frames: int | None = None, kernel: str | None = None,
                      spread: int | None = None) -> None:
        """Change the smoothing window from the next tick (any subset; checked as a scene file's would be).

        The smoothing history restarts at that tick, on the server and on every cell-codec viewer.
        """
        from dataclasses import replace

        from flatcloud.server.sim.scene import SmoothingKernel, revalidated
        with self._pending_lock:
            base = self._queued_scene
            sm = base.smoothing
            new = replace(sm, radius=sm.radius if radius is None else int(radius), frames=sm.frames if frames is None else int(frames),
                          kernel=sm.kernel if kernel is None else SmoothingKernel(kernel), spread=sm.spread if spread is None else int(spread))
            self._pending_scene = self._queued_scene = revalidated(replace(base, smoothing=new), "change (smoothing)")

    def set_effects(self, effects) -> None:
        self.queue_change("effects", effects)

    def set_probabilities(self, *, p_ext: float | None = None, p_hum: float | None = None, p_act: float | None = None) -> None:
        self.queue_change("probabilities", {"p_ext": p_ext, "p_hum": p_hum, "p_act": p_act})

    def add_ellipsoid(self, center, radii, *, p_ext: float, p_hum: float, p_act: float) -> int:
        """Place a vapour source; returns its id for :meth:`move_ellipsoid` / :meth:`remove_ellipsoid`."""
        return self.queue_change("add_ellipsoid", {"center": center, "radii": radii, "p_ext": p_ext, "p_hum": p_hum, "p_act": p_act})

    def move_ellipsoid(self, key: int, center) -> None:
        self.queue_change("move_ellipsoid", {"id": key, "center": center})

    def remove_ellipsoid(self, key: int) -> None:
        self.queue_change("remove_ellipsoid", {"id": key})
