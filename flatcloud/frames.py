"""Where ``flatcloud render`` gets its frames: a server's stream, a scene simulated here, or a state file.

Each source is a generator: first the :class:`AtlasLayout`, then
``(tick, atlas, changed tiles or None for all)`` per frame.  Bad files raise
:class:`BadInput`; a server that cannot be reached raises :class:`Unreachable`,
one that refuses raises :class:`Refused`.
"""

from __future__ import annotations

import asyncio
import contextlib
import zipfile
from collections.abc import AsyncGenerator
from typing import cast

import numpy as np

from flatcloud.errors import BadInput
from flatcloud.proto import limits


def state_frames(path: str, frames: int):
    from flatcloud.proto.atlas import AtlasLayout

    try:
        with np.load(path, allow_pickle=False) as f:
            if not hasattr(f, "files"):
                raise BadInput(f"{path}: not a state file (.npz) but a single array")
            atlas, tick = f["atlas"], int(f["tick"]) if "tick" in f.files else None
            shape = f["density"].shape if "density" in f.files else f["cld"].shape
    except BadInput:
        raise
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as exc:
        raise BadInput(f"{path}: not a state file with an atlas ({exc})") from None
    if len(shape) != 3 or not all(1 <= s <= limits.MAX_GRID_SIDE for s in shape):
        raise BadInput(f"{path}: the volume must be 3-D with sides 1..{limits.MAX_GRID_SIDE}, got shape {shape}")
    if atlas.dtype not in (np.uint8, np.uint16):
        raise BadInput(f"{path}: the atlas must be uint8 or uint16, got {atlas.dtype}")
    try:
        layout = AtlasLayout(shape[2], shape[1], shape[0], 8 if atlas.dtype == np.uint8 else 16)
    except ValueError as exc:
        raise BadInput(f"{path}: {exc}") from None
    if atlas.shape != layout.shape:
        raise BadInput(f"{path}: atlas shape {atlas.shape} does not match its volume {shape}")
    yield layout
    for _ in range(frames):
        yield tick, atlas, None


def scene_frames(path: str, frames: int, ticks: int):
    from flatcloud.server.pipeline import Pipeline
    from flatcloud.server.scene import load_scene

    scene = load_scene(path)
    yield scene.layout
    pipe = Pipeline(scene)
    pipe.step(ticks)
    for i in range(frames):
        if i:
            pipe.step()
        yield pipe.tick, pipe.atlas(), None


def stream_frames(url: str, frames: int, token: str, reconnect: bool = True):
    """Frames as the server streams them; blocks the calling thread (runs its own event loop)."""
    from flatcloud.client.session import StreamViewer, Update
    from flatcloud.client.watch import CONNECTION_ERRORS, unreachable

    viewer = StreamViewer(url, "render", token, reconnect=reconnect)
    loop = asyncio.new_event_loop()
    stream = cast(AsyncGenerator[Update, None], viewer.updates())
    try:
        def next_update():
            while True:
                try:
                    u = loop.run_until_complete(stream.__anext__())
                except StopAsyncIteration:
                    raise unreachable(url, ConnectionError("the server closed the stream")) from None
                except CONNECTION_ERRORS as exc:
                    raise unreachable(url, exc) from None
                if u.hash_ok and viewer.replica is not None:
                    return u, viewer.replica
        first, replica = next_update()
        yield replica.layout
        yield first.tick, replica.atlas, None
        for _ in range(frames - 1):
            u, replica = next_update()
            yield u.tick, replica.atlas, (None if u.kind == "keyframe" else u.tiles)
    finally:
        with contextlib.suppress(Exception):
            loop.run_until_complete(stream.aclose())
        # Whatever the connection left running (keep-alive, closing handshake) ends here, not at exit.
        pending = asyncio.all_tasks(loop)
        for task in pending:
            task.cancel()
        with contextlib.suppress(Exception):
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()
