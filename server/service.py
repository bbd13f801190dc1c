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

import numpy as np
from websockets.asyncio.server import ServerConnection, serve

from flatcloud.proto import limits
from flatcloud.proto import messages as m
from flatcloud.proto.limits import (
    CLOSE_TIMEOUT_S, HANDSHAKE_TIMEOUT_S, MAX_PER_IP, MAX_VIEWERS, PING_INTERVAL_S, PING_TIMEOUT_S,
    SHUTDOWN_GRACE_S, WRITE_LIMIT_BYTES,
)
from flatcloud.server import changes
from flatcloud.server.access import Tokens
from flatcloud.server.checkpoint import CheckpointError, CheckpointWriter
from flatcloud.server.connection import BudgetedConnection, Viewer, ViewerConnection
from flatcloud.server.encoder import DeltaEncoder
from flatcloud.server.page import process_request as serve_page
from flatcloud.server.pipeline import Pipeline
from flatcloud.server.sampling import trilinear
from flatcloud.server.scene import Scene
from flatcloud.server.stats import ServiceStats

log = logging.getLogger("flatcloud.server")


class WeatherService:
    """Simulate ``scene`` and stream it over WebSocket at ``ws://host:port``."""

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8765, *, zstd_level: int = 1,
                 token: str | None = None, tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS,
                 max_per_ip: int = MAX_PER_IP, ssl=None, light: m.Light | None = None,
                 max_ticks: int | None = None, runtime=None, checkpoint_dir: str | None = None,
                 checkpoint_every: int = 100, checkpoint_key: bytes | None = None, scene_was_given: bool = True) -> None:
        self.scene = scene
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_key = checkpoint_key
        self.scene_was_given = scene_was_given   # False: the built-in default; a checkpoint's scene wins
        self._checkpoints: CheckpointWriter | None = None
        self.failure: str | None = None            # why the tick loop stopped, if it failed (the daemon exits 1)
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
        self._pending_lock = threading.Lock()          # the loop queues changes, the tick thread takes them
        self._ellipsoids = changes.EllipsoidIds(scene.ellipsoids)   # the API's ids; changed with the pending scene
        self._density: tuple[int, np.ndarray] | None = None
        self._server = None
        self._tick_task: asyncio.Task | None = None
        self.finished = asyncio.Event()                # set when max_ticks were run or stop() was called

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
            resumed = await asyncio.to_thread(self._checkpoints.resume_point, self.scene, self.scene_was_given)
        if resumed is not None:
            self.scene = resumed.scene
            self._ellipsoids = changes.EllipsoidIds(self.scene.ellipsoids)
            self.epoch = max(self.epoch, resumed.epoch + 1)
        self.pipeline = await asyncio.to_thread(Pipeline, self.scene, None, self._runtime)
        if resumed is not None:
            await asyncio.to_thread(self.pipeline.restore, resumed.snapshot)
            log.info("resumed from %s at tick %d (epoch %d)", resumed.path, resumed.tick, self.epoch)
        self.encoder = DeltaEncoder(self.scene.layout, self.zstd_level)
        atlas = await asyncio.to_thread(self.pipeline.atlas)
        self.encoder.push(self.pipeline.tick, atlas)
        self._server = await serve(self._handler, self.host, self.port, compression=None, max_size=limits.MAX_CLIENT_FRAME_BYTES,
                                   ping_interval=PING_INTERVAL_S, ping_timeout=PING_TIMEOUT_S, write_limit=WRITE_LIMIT_BYTES,
                                   open_timeout=HANDSHAKE_TIMEOUT_S, close_timeout=CLOSE_TIMEOUT_S, ssl=self.ssl,
                                   create_connection=BudgetedConnection, process_request=serve_page)   # GET /: the browser viewer
        self.port = self._server.sockets[0].getsockname()[1]   # port 0 picks a free one
        self._tick_task = asyncio.create_task(self._tick_loop(), name="flatcloud-tick")
        log.info("serving %s on %s (%dx%dx%d, %.3g Hz, effects %s)", self.scene.source, self.url, *self.scene.size,
                 self.scene.tick_hz, ",".join(sorted(e.value for e in self.scene.effects)))

    async def stop(self) -> None:
        """Tell every viewer, stop ticking and close the listener."""
        if self._tick_task is not None:
            self._tick_task.cancel()
            await asyncio.gather(self._tick_task, return_exceptions=True)
            self._tick_task = None
        deadline = time.monotonic() + SHUTDOWN_GRACE_S
        while any(v.baseline != self.tick for v in self.viewers) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)          # let viewers receive the last tick first
        for v in list(self.viewers):
            v.session.close_with(m.ErrorCode.SHUTTING_DOWN, "server is shutting down")
            v.wake.set()
        if self._server is not None:
            deadline = time.monotonic() + SHUTDOWN_GRACE_S
            while self.viewers and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            self._server.close()
            await self._server.wait_closed()
            self._server = None
            if self.checkpoint_dir and self.failure is None:
                path = await asyncio.to_thread(self._try_checkpoint)
                if path is not None:
                    log.info("checkpoint on shutdown: %s", path)
            log.info("stopped at tick %d", self.tick)
        if self._checkpoints is not None:
            self._checkpoints.close()
        self.finished.set()

    def _try_checkpoint(self):
        """Write a checkpoint; a failure is logged, counted and shown on /healthz, and the next one tries again."""
        try:
            with self._lock:
                path = self._checkpoints.write(self.pipeline, self.epoch)
        except (CheckpointError, OSError) as exc:
            self.stats.checkpoint_failures += 1
            self.checkpoint_error = f"checkpoint at tick {self.tick} failed: {exc}"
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
        return self.encoder.newest

    # -- the tick -------------------------------------------------------------
    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.scene.tick_hz
        deadline = loop.time()
        while self.max_ticks is None or self.stats.ticks < self.max_ticks:
            deadline += period
            try:
                changed = await asyncio.to_thread(self._advance)
            except Exception as exc:        # never die silently: say why, stop serving, let the daemon exit 1
                self.failure = f"tick {self.tick + 1} failed: {type(exc).__name__}: {exc}"
                log.exception("%s; the service stops", self.failure)
                break
            for v in list(self.viewers):
                if changed is not None and not v.session.closed and v.baseline is not None:
                    v.session.send(m.SceneUpdate(self.tick, self.summary(changed)))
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
        with self._lock:
            if changed is not None:
                self.pipeline.set_scene(changed)
                self.scene = changed
                log.info("weather changed at tick %d", self.pipeline.tick)
            self.pipeline.step()
            atlas = self.pipeline.atlas()
            tick = self.pipeline.tick
        self.encoder.push(tick, atlas)
        if self.checkpoint_dir and tick % self.checkpoint_every == 0:
            self._try_checkpoint()
        self.stats.record_tick(time.perf_counter() - t0)
        return changed

    # -- viewers --------------------------------------------------------------
    def summary(self, scene: Scene | None = None) -> m.SceneSummary:
        scene = scene or self.scene
        return m.SceneSummary(scene.layout, scene.tick_hz, tuple(sorted(e.value for e in scene.effects)), self.light,
                              scene.seed, scene.source)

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
            base = self._pending_scene or self.scene
            self._pending_scene, new_id = changes.apply(kind, base, self._ellipsoids, arg)
        return new_id

    def set_wind(self, speeds) -> None:
        """Wind speeds per layer (cells per tick along +x), from the next tick."""
        self._queue_change("wind", speeds)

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
