"""A flatcloud daemon inside a test: served from a thread with its own event loop, on a free loopback port.

For users' integration tests (the pytest plugin, ``plugin.py``, hands these out as fixtures) and our own:

* :func:`replay_daemon` serves a recording (no OpenCL; the built-in :func:`builtin_recording` by default);
* :func:`live_daemon` simulates a scene (OpenCL);
* :meth:`Daemon.wait_for_tick`, :func:`watch` (a headless viewer, synchronous) and :func:`assert_replica` (the
  viewer's replica is the server's atlas of its tick, texel for texel).

Each daemon has a viewer token and an admin token of its own (:attr:`Daemon.tokens`); :meth:`Daemon.stop` closes
it and gives the port back.
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from collections.abc import AsyncGenerator
from typing import Any, cast

import numpy as np

START_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class DaemonTokens:
    viewer: str
    admin: str


def builtin_recording() -> Path:
    """A recording of the built-in scene that ships with flatcloud (``flatcloud replay`` of it needs no OpenCL)."""
    return Path(str(resources.files("flatcloud.testing").joinpath("data/default.mcap")))


class Daemon:
    """A started service (a WeatherService or a ReplayService) and the loop thread it runs in."""

    def __init__(self, make, kind: str) -> None:
        self.kind = kind
        self.tokens = DaemonTokens(secrets.token_urlsafe(12), secrets.token_urlsafe(12))
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.service: Any = None
        self._thread = threading.Thread(target=self._run, args=(make,), name=f"flatcloud-{kind}-daemon", daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise TimeoutError(f"the {kind} daemon did not start in {START_TIMEOUT_S:g} s")
        if self._error is not None:
            raise self._error

    def _run(self, make) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            from flatcloud.server.serve.access import Tokens

            self.service = make(Tokens.of(viewer=[self.tokens.viewer], admin=[self.tokens.admin]))
            self._loop.run_until_complete(self.service.start())
        except BaseException as exc:          # handed to the test's thread, raised there
            self._error = exc
            self._loop.close()
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()

    @property
    def url(self) -> str:
        return self.service.url

    @property
    def tick(self) -> int | None:
        """The newest tick the daemon serves."""
        return self.service.newest if self.kind == "replay" else self.service.tick

    def run(self, coro, timeout: float = 30.0):
        """Run ``coro`` on the daemon's loop (the embedding API: ``d.run(d.service.density_at(points))``)."""
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def wait_for_tick(self, tick: int, timeout: float = 30.0) -> int:
        """Block until the daemon serves ``tick`` or later; returns the tick it serves."""
        end = time.monotonic() + timeout
        while (self.tick or -1) < tick:
            if time.monotonic() > end:
                raise TimeoutError(f"the daemon did not reach tick {tick} in {timeout:g} s (it is at {self.tick})")
            time.sleep(0.01)
        return self.tick or tick

    def atlas_at(self, tick: int) -> np.ndarray | None:
        """The atlas the daemon served at ``tick``, while it still holds it (None after)."""
        if self.kind == "replay":
            return self.service.feeder.atlas(tick)
        return self.service.encoder.atlas(tick)

    def density_at(self, positions) -> np.ndarray:
        """Density in [0, 1] at world positions (N, 3) in cells, trilinear, as the embedding API gives it: a live
        daemon's own; a replay's from the atlas it serves now (so quantised to the atlas's bits)."""
        if self.kind == "live":
            return self.run(self.service.density_at(positions))
        from flatcloud.server.sim.sampling import trilinear

        tick = self.tick
        atlas = self.atlas_at(tick) if tick is not None else None
        if atlas is None:
            raise RuntimeError("the replay serves no tick yet")
        layout = self.service.feeder.layout
        density = layout.unpack(atlas).astype(np.float64) / layout.max_value
        return trilinear(density, np.asarray(positions, dtype=np.float64).reshape(-1, 3))

    @property
    def port(self) -> int:
        return self.service.port

    def stop(self) -> None:
        if self._loop.is_closed():
            return
        if self.service is not None and self._thread.is_alive():
            with contextlib.suppress(Exception):
                self.run(self.service.stop(), timeout=30.0)
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(30.0)
        self._loop.close()

    def __enter__(self) -> "Daemon":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def replay_daemon(recording: str | Path | None = None, *, speed: float = 1.0, loop: bool = True,
                  from_tick: int | None = None) -> Daemon:
    """``flatcloud replay`` of ``recording`` (default: the built-in one) on a free port; no OpenCL."""
    from flatcloud.server.replay.service import ReplayService

    path = recording or builtin_recording()
    return Daemon(lambda tokens: ReplayService(path, port=0, speed=speed, loop=loop, from_tick=from_tick, tokens=tokens), "replay")


def live_daemon(scene=None, **service_options) -> Daemon:
    """``flatcloud serve`` of ``scene`` (a Scene, a TOML path, or None for the built-in one) on a free port (OpenCL)."""
    from flatcloud.server.serve.service import WeatherService
    from flatcloud.server.sim.scene import Scene, load_scene

    chosen = scene if isinstance(scene, Scene) else load_scene(scene)
    return Daemon(lambda tokens: WeatherService(chosen, port=0, tokens=tokens, **service_options), "live")


@dataclass
class Watched:
    """What a headless viewer saw: every update, and its replica and Welcome at the end."""

    updates: list = field(default_factory=list)
    replica: Any = None
    welcome: Any = None

    @property
    def tick(self) -> int | None:
        return self.replica.tick if self.replica is not None else None


def watch(url: str, *, ticks: int | None = None, until: int | None = None, codec: str = "auto", token: str = "",
          timeout: float = 60.0) -> Watched:
    """Watch ``url`` like ``flatcloud watch`` (``ticks`` past the first frame, or up to tick ``until``); synchronous."""
    from flatcloud.client.session import CODEC_NAMES, StreamViewer, Update
    from flatcloud.client.watch import reached

    if ticks is None and until is None:
        raise ValueError("watch needs ticks= or until=")
    seen = Watched()

    async def main() -> None:
        viewer = StreamViewer(url, "flatcloud-test", token, reconnect=True, codecs=CODEC_NAMES[codec])
        first = None
        async with contextlib.aclosing(cast(AsyncGenerator[Update, None], viewer.updates())) as stream:
            async for u in stream:
                first = u.tick if first is None else first
                seen.updates.append(u)
                seen.replica, seen.welcome = viewer.replica, viewer.welcome
                if reached(u.tick, first, ticks, until):
                    return
    asyncio.run(asyncio.wait_for(main(), timeout))
    return seen


def assert_replica(daemon: Daemon, watched: Watched) -> None:
    """The viewer's replica is exact: valid, every hash checked, and its atlas the one the daemon served at its tick."""
    replica = watched.replica
    assert replica is not None and replica.valid, "the viewer holds no valid replica"
    bad = [u.tick for u in watched.updates if not u.hash_ok]
    assert not bad, f"hash mismatches at ticks {bad[:10]}"
    served = daemon.atlas_at(replica.tick)
    assert served is not None, f"the daemon no longer holds tick {replica.tick}"
    differ = int(np.count_nonzero(served != replica.atlas))
    assert differ == 0, f"the replica differs from the served atlas of tick {replica.tick} in {differ} texels"
