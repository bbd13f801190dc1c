"""Helpers for the streaming tests: scenes, offline atlases, a bare viewer over a raw socket."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
from websockets.asyncio.client import connect

from flatcloud.client.replica import AtlasReplica
from flatcloud.proto import messages as m
from flatcloud.proto.session import ViewerSession
from flatcloud.server.pipeline import Pipeline
from flatcloud.server.scene import Ellipsoid, default_scene


def small_scene(tick_hz=100.0, size=(32, 24, 12), **kw):
    base = default_scene()
    nx, ny, nz = size
    e = Ellipsoid(((nx - 1) / 2, (ny - 1) / 2, nz / 3), (nx / 3, ny / 3, nz / 4), 0.001, 0.2, 0.01)
    fields = dict(size=size, tick_hz=tick_hz, ellipsoids=(e,), wind=(0.0, 0.5, 1.0), source="<stream test>")
    return replace(base, **{**fields, **kw})


def offline_atlases(scene, ticks: int) -> dict[int, np.ndarray]:
    p = Pipeline(scene)
    out = {0: p.atlas()}
    for t in range(1, ticks + 1):
        p.step()
        out[t] = p.atlas()
    return out


async def wait_for(predicate, timeout=30.0, step=0.01):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            raise TimeoutError("condition not reached")
        await asyncio.sleep(step)


class BareViewer:
    """A viewer built from the sans-I/O pieces over a websockets client whose reading the test controls."""

    def __init__(self, url: str, name: str = "bare", rcvbuf: int | None = None) -> None:
        self.url, self.name, self.rcvbuf = url, name, rcvbuf
        self.session = ViewerSession(viewer_name=name)
        self.replica: AtlasReplica | None = None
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
            if isinstance(event, m.Welcome):
                self.replica = AtlasReplica(event.scene.layout)
            elif isinstance(event, (m.Keyframe, m.Delta)):
                applied = self.replica.apply(event)
                self.applied.append((applied.tick, applied.hash_ok))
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
    deadline = time.monotonic() + 60
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"the daemon did not start (exit code {proc.poll()})")
        time.sleep(0.05)
    return proc, [int(p) for p in port_file.read_text().split()]
