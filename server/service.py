"""The weather service: one simulation, streamed to every connected viewer.

Theory of operation
-------------------
One asyncio task ticks at the scene's rate.  Each tick runs in a worker
thread (the OpenCL pipeline and the encoder release the GIL): apply pending
weather changes, step the automaton, read the atlas, push it to the
:class:`~flatcloud.server.encoder.DeltaEncoder`, which encodes the tick's
delta once.  Then every viewer's sender task is woken.

Each viewer has a *latest-only mailbox*: its sender wakes, asks the encoder
for the frame from the viewer's baseline to the newest tick, sends it, and
moves the baseline.  Ticks that passed while a send was blocked are skipped,
never queued, so a slow or stalled viewer costs the tick loop nothing and
holds at most one frame (plus the socket's write buffer) on the server.
All writes to a socket go through its sender task; the receive loop only
feeds the sans-I/O :class:`~flatcloud.proto.session.ServerSession`.

Embedding: ``async with WeatherService(scene) as svc: ...`` inside a game
backend; :meth:`density_at` samples the current density for gameplay and the
``set_*``/``*_ellipsoid`` methods change the weather at run time (applied at
the next tick; viewers see them through the same stream).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np
import websockets
from websockets.asyncio.server import ServerConnection, serve

import flatcloud
from flatcloud.proto import limits
from flatcloud.proto import messages as m
from flatcloud.proto.limits import (
    CLOSE_TIMEOUT_S, HANDSHAKE_TIMEOUT_S, MAX_PER_IP, MAX_VIEWERS, PING_INTERVAL_S, PING_TIMEOUT_S,
    SHUTDOWN_GRACE_S, WRITE_LIMIT_BYTES,
)
from flatcloud.proto.session import Closed, ServerSession, Violation
from flatcloud.server.access import Tokens
from flatcloud.server.checkpoint import newest_valid, write_checkpoint
from flatcloud.server.encoder import DeltaEncoder
from flatcloud.server.pipeline import Pipeline
from flatcloud.server.scene import Effect, Ellipsoid, Scene, SceneError, revalidated

log = logging.getLogger("flatcloud.server")


@dataclass(eq=False)
class Viewer:
    name: str
    peer: str
    session: ServerSession
    ws: ServerConnection | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    baseline: int | None = None
    frames_sent: int = 0
    keyframes_sent: int = 0
    bytes_sent: int = 0
    skipped: int = 0


@dataclass
class ServiceStats:
    ticks: int = 0
    overruns: int = 0
    tick_s: list[float] = field(default_factory=list)   # last TICK_HISTORY tick durations
    tick_s_total: float = 0.0
    last_tick_at: float = field(default_factory=time.monotonic)
    connects: int = 0
    rejected: dict[str, int] = field(default_factory=dict)   # by reason
    resyncs: int = 0
    # totals of viewers that have left (connected viewers keep their own)
    bytes_sent: int = 0
    skipped: int = 0
    keyframes: int = 0

    TICK_HISTORY = 1024

    @property
    def rejections(self) -> int:
        return sum(self.rejected.values())

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def record_tick(self, seconds: float) -> None:
        self.ticks += 1
        self.tick_s_total += seconds
        self.last_tick_at = time.monotonic()
        self.tick_s.append(seconds)
        if len(self.tick_s) > self.TICK_HISTORY:
            del self.tick_s[: len(self.tick_s) - self.TICK_HISTORY]


class WeatherService:
    """Simulate ``scene`` and stream it over WebSocket at ``ws://host:port``."""

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8765, *, zstd_level: int = 1,
                 token: str | None = None, tokens: Tokens | None = None, max_viewers: int = MAX_VIEWERS,
                 max_per_ip: int = MAX_PER_IP, ssl=None, light: m.Light | None = None,
                 max_ticks: int | None = None, runtime=None, checkpoint_dir: str | None = None,
                 checkpoint_every: int = 100) -> None:
        self.scene = scene
        self.checkpoint_dir = checkpoint_dir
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
        self._ellipsoids = dict(enumerate(scene.ellipsoids))
        self._next_ellipsoid = itertools.count(len(scene.ellipsoids))
        self._density: tuple[int, np.ndarray] | None = None
        self._server = None
        self._tick_task: asyncio.Task | None = None
        self.finished = asyncio.Event()                # set when max_ticks were run or stop() was called

    # -- life cycle -----------------------------------------------------------
    async def start(self) -> None:
        resumed = await asyncio.to_thread(newest_valid, self.checkpoint_dir) if self.checkpoint_dir else None
        if resumed is not None:
            if resumed.scene.size != self.scene.size:
                raise SceneError(f"{resumed.path}: checkpoint is for a {list(resumed.scene.size)} grid, the scene asks for {list(self.scene.size)}")
            self.scene = resumed.scene
            self._ellipsoids = dict(enumerate(self.scene.ellipsoids))
            self._next_ellipsoid = itertools.count(len(self.scene.ellipsoids))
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
                                   open_timeout=HANDSHAKE_TIMEOUT_S, close_timeout=CLOSE_TIMEOUT_S, ssl=self.ssl)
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
            if self.checkpoint_dir:
                path = await asyncio.to_thread(self._checkpoint)
                log.info("checkpoint on shutdown: %s", path)
            log.info("stopped at tick %d", self.tick)
        self.finished.set()

    def _checkpoint(self):
        with self._lock:
            return write_checkpoint(self.checkpoint_dir, self.pipeline, self.epoch)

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
            changed = await asyncio.to_thread(self._advance)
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
            self._checkpoint()
        self.stats.record_tick(time.perf_counter() - t0)
        return changed

    # -- viewers --------------------------------------------------------------
    def summary(self, scene: Scene | None = None) -> m.SceneSummary:
        scene = scene or self.scene
        return m.SceneSummary(scene.layout, scene.tick_hz, tuple(sorted(e.value for e in scene.effects)), self.light,
                              scene.seed, scene.source)

    async def _handler(self, ws: ServerConnection) -> None:
        ip = ws.remote_address[0] if ws.remote_address else "?"
        self._per_ip[ip] = self._per_ip.get(ip, 0) + 1
        try:
            await self._serve_viewer(ws, ip)
        finally:
            self._per_ip[ip] -= 1
            if not self._per_ip[ip]:
                del self._per_ip[ip]

    async def _serve_viewer(self, ws: ServerConnection, ip: str) -> None:
        peer = "%s:%s" % ws.remote_address[:2] if ws.remote_address else "?"
        session = ServerSession()
        if self._per_ip[ip] > self.max_per_ip:
            await self._refuse(ws, session, peer, m.ErrorCode.SERVER_FULL, f"too many connections from {ip} (limit {self.max_per_ip})")
            return
        try:
            first = await asyncio.wait_for(ws.recv(), HANDSHAKE_TIMEOUT_S)
        except (TimeoutError, asyncio.TimeoutError):
            await self._refuse(ws, session, peer, m.ErrorCode.BAD_FRAME, f"no hello within {HANDSHAKE_TIMEOUT_S:g} s")
            return
        except websockets.ConnectionClosed:
            return
        events = _feed(session, first)
        hello = events[0] if events and isinstance(events[0], m.Hello) else None
        if hello is None:
            why = events[0].message if events and isinstance(events[0], (Violation, Closed)) else "expected a hello"
            await self._refuse(ws, session, peer, None, why)
            return
        if self.tokens is not None and not self.tokens.may_view(hello.token):
            await self._refuse(ws, session, peer, m.ErrorCode.UNAUTHORIZED, "wrong or missing token")
            return
        if len(self.viewers) >= self.max_viewers:
            await self._refuse(ws, session, peer, m.ErrorCode.SERVER_FULL, f"server is full ({self.max_viewers} viewers)")
            return
        session.accept(m.Welcome(self.summary(), self.epoch, f"flatcloud {flatcloud.__version__}"))
        viewer = Viewer(hello.viewer_name or "anonymous", peer, session, ws)
        self.viewers.add(viewer)
        self.stats.connects += 1
        log.info("viewer %r connected from %s (%d viewers)", viewer.name, peer, len(self.viewers))
        viewer.wake.set()
        sender = asyncio.create_task(self._send_loop(ws, viewer), name=f"flatcloud-send-{viewer.name}")
        reason = "connection closed by the viewer"
        try:
            async for data in ws:
                for event in _feed(session, data):
                    if isinstance(event, m.KeyframeRequest):
                        log.info("viewer %r asked for a keyframe (%s)", viewer.name, event.reason)
                        viewer.baseline = None
                        self.stats.resyncs += 1
                    elif isinstance(event, m.WeatherChange):
                        session.send(self._weather_change(event, viewer))
                    elif isinstance(event, Violation):
                        reason = f"protocol violation: {event.message}"
                    elif isinstance(event, Closed):
                        reason = f"viewer sent error {event.code.name}: {event.message}"
                viewer.wake.set()
                if session.closed:
                    break
        except websockets.ConnectionClosed as exc:
            reason = f"connection lost ({exc.rcvd.reason if exc.rcvd and exc.rcvd.reason else 'no close frame'})"
        finally:
            if session.closed and not sender.done():
                try:
                    await asyncio.wait_for(asyncio.shield(sender), SHUTDOWN_GRACE_S)
                except (TimeoutError, asyncio.TimeoutError):
                    pass
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
            self.viewers.discard(viewer)
            self.stats.bytes_sent += viewer.bytes_sent
            self.stats.skipped += viewer.skipped
            self.stats.keyframes += viewer.keyframes_sent
            log.info("viewer %r from %s closed: %s (sent %d frames, %d keyframes, skipped %d)", viewer.name, peer, reason,
                     viewer.frames_sent, viewer.keyframes_sent, viewer.skipped)

    async def _refuse(self, ws, session: ServerSession, peer: str, code: m.ErrorCode | None, why: str) -> None:
        if code is not None:
            session.reject(code, why)
        self.stats.reject(code.name.lower() if code is not None else "protocol")
        log.info("refused %s: %s", peer, why)
        try:
            for data in session.data_to_send():
                await ws.send(data)
            await ws.close(1008 if code is m.ErrorCode.UNAUTHORIZED else 1002, why[:120])
        except websockets.ConnectionClosed:
            pass

    async def _send_loop(self, ws: ServerConnection, viewer: Viewer) -> None:
        session = viewer.session
        try:
            while True:
                await viewer.wake.wait()
                viewer.wake.clear()
                for data in session.data_to_send():
                    await ws.send(data)
                if session.closed:
                    await ws.close()
                    return
                enc = self.encoder.frame_for(viewer.baseline)
                if enc is None:
                    continue
                if viewer.baseline is not None:
                    viewer.skipped += enc.tick - viewer.baseline - 1    # ticks it never saw one by one
                if enc.base_tick is None:
                    viewer.keyframes_sent += 1
                    if viewer.baseline is not None:
                        log.info("viewer %r fell %d ticks behind its baseline: keyframe", viewer.name, enc.tick - viewer.baseline)
                session.send_encoded(enc.data)
                for data in session.data_to_send():
                    await ws.send(data)
                viewer.baseline = enc.tick
                viewer.frames_sent += 1
                viewer.bytes_sent += len(enc.data)
        except websockets.ConnectionClosed:
            pass

    def _weather_change(self, req: m.WeatherChange, viewer: Viewer) -> m.ChangeResult:
        """A WeatherChange from the protocol: admin token first, then the same checks as the API."""
        def refuse(why: str) -> m.ChangeResult:
            log.info("weather change %d from %r refused: %s", req.request_id, viewer.name, why)
            return m.ChangeResult(req.request_id, False, why)
        if self.tokens is None or not self.tokens.admin:
            self.stats.reject("change_disabled")
            return refuse("weather changes over the protocol are disabled (no admin tokens configured)")
        if not self.tokens.may_change(req.admin_token):
            self.stats.reject("wrong_admin_token")
            return refuse("wrong admin token")
        try:
            change = json.loads(req.change)
            if not isinstance(change, dict) or len(change) != 1:
                raise ValueError("a change is a JSON object with exactly one key")
            (kind, arg), = change.items()
            new_id = -1
            if kind == "wind":
                self.set_wind(arg)
            elif kind == "effects":
                self.set_effects(arg)
            elif kind == "probabilities":
                self.set_probabilities(**arg)
            elif kind == "add_ellipsoid":
                new_id = self.add_ellipsoid(arg["center"], arg["radii"], p_ext=arg["p_ext"], p_hum=arg["p_hum"], p_act=arg["p_act"])
            elif kind == "move_ellipsoid":
                self.move_ellipsoid(int(arg["id"]), arg["center"])
            elif kind == "remove_ellipsoid":
                self.remove_ellipsoid(int(arg["id"]))
            else:
                raise ValueError(f"unknown change {kind!r} (known: wind, effects, probabilities, add_ellipsoid, move_ellipsoid, remove_ellipsoid)")
        except (ValueError, TypeError, KeyError, SceneError) as exc:
            return refuse(str(exc).strip("'\""))
        log.info("weather change %d from %r: %s", req.request_id, viewer.name, kind)
        return m.ChangeResult(req.request_id, True, "", new_id, self.tick + 1)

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

    def _change(self, source: str, **fields) -> None:
        with self._pending_lock:
            base = self._pending_scene or self.scene
            scene = replace(base, **fields)
            self._pending_scene = revalidated(scene, f"change ({source})")   # keeps the name; counts the change

    def set_wind(self, speeds) -> None:
        """Wind speeds per layer (cells per tick along +x), from the next tick."""
        self._change("wind", wind=tuple(float(v) for v in np.atleast_1d(speeds)))

    def set_effects(self, effects) -> None:
        self._change("effects", effects=frozenset(Effect(e) for e in effects))

    def set_probabilities(self, *, p_ext: float | None = None, p_hum: float | None = None, p_act: float | None = None) -> None:
        given = {k: v for k, v in (("p_ext", p_ext), ("p_hum", p_hum), ("p_act", p_act)) if v is not None}
        self._change("probabilities", **given)

    def add_ellipsoid(self, center, radii, *, p_ext: float, p_hum: float, p_act: float) -> int:
        """Place a vapour source; returns its id for :meth:`move_ellipsoid` / :meth:`remove_ellipsoid`."""
        key = next(self._next_ellipsoid)
        candidate = dict(self._ellipsoids)
        candidate[key] = Ellipsoid(tuple(map(float, center)), tuple(map(float, radii)), p_ext, p_hum, p_act)
        self._change("ellipsoids", ellipsoids=tuple(candidate.values()))
        self._ellipsoids = candidate
        return key

    def move_ellipsoid(self, key: int, center) -> None:
        candidate = dict(self._ellipsoids)
        candidate[key] = replace(candidate[self._ellipsoid(key)], center=tuple(map(float, center)))
        self._change("ellipsoids", ellipsoids=tuple(candidate.values()))
        self._ellipsoids = candidate

    def remove_ellipsoid(self, key: int) -> None:
        candidate = dict(self._ellipsoids)
        del candidate[self._ellipsoid(key)]
        self._change("ellipsoids", ellipsoids=tuple(candidate.values()))
        self._ellipsoids = candidate

    def _ellipsoid(self, key: int) -> int:
        if key not in self._ellipsoids:
            raise KeyError(f"no ellipsoid with id {key} (ids: {sorted(self._ellipsoids)})")
        return key


def _feed(session: ServerSession, data: bytes | str) -> list:
    if isinstance(data, str):
        return [session.close_with(m.ErrorCode.BAD_FRAME, "text messages are not part of the protocol; frames are binary")]
    return session.receive(data)


def trilinear(volume: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Sample a (nz, ny, nx) volume at (x, y, z) points; 0 outside."""
    nz, ny, nx = volume.shape
    padded = np.pad(volume, 1)
    x, y, z = (pts[:, a] + 1.0 for a in range(3))   # padded coordinates
    inside = (x >= 0) & (x <= nx + 1) & (y >= 0) & (y <= ny + 1) & (z >= 0) & (z <= nz + 1)
    x, y, z = np.clip(x, 0, nx + 1), np.clip(y, 0, ny + 1), np.clip(z, 0, nz + 1)
    i0, j0, k0 = (np.minimum(np.floor(c).astype(int), n) for c, n in ((x, nx), (y, ny), (z, nz)))
    fx, fy, fz = x - i0, y - j0, z - k0
    out = np.zeros(len(pts))
    for dk, wz in ((0, 1 - fz), (1, fz)):
        for dj, wy in ((0, 1 - fy), (1, fy)):
            for di, wx in ((0, 1 - fx), (1, fx)):
                out += wz * wy * wx * padded[k0 + dk, j0 + dj, i0 + di]
    return np.where(inside, out, 0.0)
