"""Test helpers: scenes built in code, random states, offline atlases, a bare viewer, a daemon in a process.

Fixtures live in ``conftest.py``; tests import these with ``from helpers import ...``.
"""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.replica import AtlasReplica
from flatcloud.core.ports import ServerDidNotStart, wait_for_port_file
from flatcloud.proto import bitplanes
from flatcloud.proto import messages
from flatcloud.proto.cell_stream import settings_of
from flatcloud.proto.session import ViewerSession
from flatcloud.server.encode.cell_encoder import CellEncoder
from flatcloud.server.serve.core import ServingCore
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.sim.scene import Effect, Ellipsoid, Scene, Smoothing, SmoothingKernel, default_scene
from flatcloud.server.sim.state import CloudState
from flatcloud.server.sim.twin import ReferenceSimulation

DAEMON_START_TIMEOUT_S = 60.0

ROOT = Path(__file__).resolve().parents[1]    # the repository: tests/ sits at its top
TESTS = ROOT / "tests"
DENSITY_TOLERANCE = 1e-6    # float32 density on a device against the twin's float64


# -- scenes ----------------------------------------------------------------------

def make_scene(size=(37, 19, 5), effects=tuple(Effect), wind=(0.0, 1.0, -0.5, 2.25), radius=1, frames=2,
               kernel="box", spread=1, bits=8, seed=11, p_ext=0.05, p_hum=0.02, p_act=0.005, ellipsoids=None,
               tick_hz=Scene.tick_hz, source="<test>") -> Scene:
    """The one test-scene builder; by default a scene exercising every rule on a small, odd-sized grid."""
    nx, ny, nz = size
    if ellipsoids is None:
        ellipsoids = (Ellipsoid(center=((nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 3), radii=(nx / 3, ny / 3, max(nz / 2, 1)),
                                p_ext=p_ext / 10, p_hum=min(1.0, p_hum * 10), p_act=min(1.0, p_act * 20)),)
    return Scene(size=size, seed=seed, tick_hz=tick_hz, effects=frozenset(Effect(e) for e in effects), p_ext=p_ext, p_hum=p_hum,
                 p_act=p_act, ellipsoids=ellipsoids, wind=tuple(wind[: nz]), smoothing=Smoothing(radius, frames, SmoothingKernel(kernel), spread),
                 atlas_bits=bits, source=source)


def small_scene(tick_hz=100.0, size=(32, 24, 12), **kw) -> Scene:
    """The streaming tests' scene: the built-in scene's rules and rates on a small grid, one vapour source, a breeze aloft."""
    base = default_scene()
    nx, ny, nz = size
    e = Ellipsoid(((nx - 1) / 2, (ny - 1) / 2, nz / 3), (nx / 3, ny / 3, nz / 4), 0.001, 0.2, 0.01)
    like_base = dict(effects=base.effects, seed=base.seed, p_ext=base.p_ext, p_hum=base.p_hum, p_act=base.p_act,
                     radius=base.smoothing.radius, frames=base.smoothing.frames, kernel=base.smoothing.kernel,
                     spread=base.smoothing.spread, bits=base.atlas_bits)
    return make_scene(size, **{**like_base, "tick_hz": tick_hz, "ellipsoids": (e,), "wind": (0.0, 0.5, 1.0),
                               "source": "<stream test>", **kw})


def random_state(shape, seed=0, density=(0.4, 0.1, 0.2), tick=0) -> CloudState:
    rng = np.random.default_rng(seed)
    return CloudState(*(rng.random(shape) < d for d in density), tick=tick)


def offline_atlases(scene, ticks: int) -> dict[int, np.ndarray]:
    """The atlases of ticks 0..ticks, simulated in this process."""
    p = Pipeline(scene)
    out = {0: p.atlas()}
    for t in range(1, ticks + 1):
        p.step()
        out[t] = p.atlas()
    return out


# -- streaming -------------------------------------------------------------------

async def wait_for(predicate, timeout=30.0, step=0.01):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            raise TimeoutError("condition not reached")
        await asyncio.sleep(step)


class BareViewer:
    """A viewer built from the sans-I/O pieces over a websockets client whose reading the test controls."""

    def __init__(self, url: str, name: str = "bare", rcvbuf: int | None = None, codecs=()) -> None:
        self.url, self.name, self.rcvbuf = url, name, rcvbuf
        self.session = ViewerSession(viewer_name=name, codecs=tuple(codecs))
        self.replica: AtlasReplica | CellReplica | None = None
        self.frames: list = []          # (kind, base_tick, tick) of every frame applied
        self.applied: list[tuple[int, bool]] = []

    async def __aenter__(self):
        sock = None
        if self.rcvbuf:
            host, port = self.url.removeprefix("ws://").split(":")
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
            sock.connect((host, int(port)))
            sock.setblocking(False)
        self._cm = connect(self.url, sock=sock, compression=None, max_size=None, max_queue=1, ping_interval=None)
        self.ws = await self._cm.__aenter__()
        for data in self.session.data_to_send():
            await self.ws.send(data)
        return self

    async def __aexit__(self, *exc):
        await self._cm.__aexit__(*exc)

    async def read_one(self, timeout=10.0):
        data = await asyncio.wait_for(self.ws.recv(), timeout)
        for event in self.session.receive(data):
            if isinstance(event, messages.Welcome):
                cells = event.codec is messages.Codec.CELLS
                self.replica = CellReplica(event.scene.layout, event.scene) if cells else AtlasReplica(event.scene.layout)
            elif isinstance(event, messages.SceneUpdate) and isinstance(self.replica, CellReplica):
                self.replica.scene_update(event.tick, event.scene)
            elif isinstance(event, (messages.Keyframe, messages.Delta, messages.CellKeyframe, messages.CellDelta)):
                applied = self.replica.apply(event)
                self.applied.append((applied.tick, applied.hash_ok))
                self.frames.append((applied.kind, getattr(event, "base_tick", None), applied.tick))
                if not applied.hash_ok:
                    self.session.request_keyframe("hash mismatch")
        for out in self.session.data_to_send():
            await self.ws.send(out)
        return data


def start_daemon(folder, *args, log=None):
    """``flatcloud serve --port 0`` in a process; returns (process, ports from its port file, as ints)."""
    port_file = folder / f"ports-{time.monotonic_ns()}"
    proc = subprocess.Popen([sys.executable, "-m", "flatcloud", "serve", "--port-file", str(port_file), *args],
                            stdout=log or subprocess.DEVNULL, stderr=subprocess.STDOUT if log else subprocess.DEVNULL)
    try:
        return proc, wait_for_port_file(port_file, proc, DAEMON_START_TIMEOUT_S)
    except ServerDidNotStart as exc:
        proc.kill()
        raise RuntimeError(f"the daemon did not start: {exc}") from None


def summary(scene) -> messages.SceneSummary:
    return messages.SceneSummary(scene.layout, scene.tick_hz, tuple(sorted(e.value for e in scene.effects)), messages.Light(), scene.seed,
                          scene.source, settings_of(scene.smoothing, scene.wind))


class Room:
    """The service's serving core (server/serve/core.py) fed by the NumPy simulation, no sockets, and cell viewers that
    each read at their own pace (the SceneUpdates the core says, then the frame) and check every frame."""

    def __init__(self, scene) -> None:
        self.sim = ReferenceSimulation(scene)
        atlas = self.sim.atlas()
        self.core = ServingCore(scene, self.sim.tick, atlas, codecs=(messages.Codec.CELLS, messages.Codec.ATLAS))
        self.truth = {self.sim.tick: atlas}
        self.core.push_cells(self.sim.tick, bitplanes.pack(self.sim.state().cld))
        self.viewers: list[list] = []       # [replica, told tick, period, keyframes, frames]
        self._changed = None

    @property
    def encoder(self) -> CellEncoder:
        assert self.core.cells is not None
        return self.core.cells

    @property
    def timeline(self):
        return self.core.timeline()

    def push(self) -> None:
        """The simulation's current tick into the core (as the service's tick thread pushes it)."""
        sim = self.sim
        atlas = sim.atlas()
        self.truth[sim.tick] = atlas
        self.core.push(sim.tick, atlas, bitplanes.pack(sim.state().cld), self._changed)
        self._changed = None

    def join(self, period: int = 1) -> None:
        first, scene = self.core.scene_at(self.sim.tick)
        self.viewers.append([CellReplica(scene.layout, summary(scene)), first, period, 0, 0])

    def change(self, new) -> None:
        self.sim.set_scene(new)
        self._changed = new

    def tick(self) -> None:
        self.sim.step()
        self.push()
        for v in self.viewers:
            rep, told, period = v[0], v[1], v[2]
            if self.sim.tick % period:
                continue
            step = self.core.next_send(messages.Codec.CELLS, rep.tick if rep.valid else None, told)
            if step is None:
                continue
            for first, scene in step.scenes:
                rep.scene_update(first, summary(scene))
                v[1] = first
            enc, frame = step.frame, messages.decode(step.frame.data)
            applied = rep.apply(frame)
            assert applied.hash_ok, f"tick {enc.tick}: {type(frame).__name__} from {enc.base_tick} did not hash right"
            assert np.array_equal(rep.atlas, self.truth[rep.tick])
            v[3] += isinstance(frame, messages.CellKeyframe)
            v[4] += 1


def compare(dev, cpu):
    got, want = dev.state(), cpu.state()
    for name in ("hum", "act", "cld"):
        a, b = getattr(got, name), getattr(want, name)
        assert np.array_equal(a, b), f"{name} differs in {np.count_nonzero(a != b)} cells at tick {want.tick}"
    assert got.tick == want.tick
    atlas_dev, atlas_cpu = dev.atlas(), cpu.atlas()
    assert atlas_dev.dtype == atlas_cpu.dtype and np.array_equal(atlas_dev, atlas_cpu), f"atlas differs at tick {want.tick}"
    np.testing.assert_allclose(dev.density(), cpu.density(), rtol=0, atol=DENSITY_TOLERANCE)


def blob(shape=(8, 10, 12), bits=16):
    z, y, x = np.indices(shape) + 0.5
    nz, ny, nx = shape
    d = np.clip(1.2 - ((x - nx / 2) ** 2 / (nx / 3) ** 2 + (y - ny / 2) ** 2 / (ny / 3) ** 2 + (z - nz / 2) ** 2 / (nz / 3) ** 2), 0, 1)
    top = (1 << bits) - 1
    return np.rint(d * top) / top


# -- recordings ---------------------------------------------------------------------

def record_live(path, scene, ticks: int, keyframe_every: int = 20, codecs=(messages.Codec.CELLS, messages.Codec.ATLAS)):
    """Record ``ticks`` ticks of a live service of ``scene`` to ``path`` (flatcloud/recording); returns the run's figures."""
    from flatcloud.recording.recorder import record
    from flatcloud.server.serve.service import WeatherService

    async def main():
        async with WeatherService(scene, port=0) as svc:
            return await record(svc.url, path, ticks=ticks, keyframe_every=keyframe_every, codecs=codecs)
    return asyncio.run(main())


#: The start of a child script that must not import pyopencl: any import of it fails (the replay tests run with the
#: OpenCL drivers hidden too, an empty OCL_ICD_VENDORS directory).
NO_PYOPENCL = r"""
import importlib.abc, sys

class NoOpenCL(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "pyopencl" or name.startswith("pyopencl."):
            raise ImportError("pyopencl imported where no OpenCL may be used")
sys.meta_path.insert(0, NoOpenCL())
"""
