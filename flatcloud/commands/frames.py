"""Where ``flatcloud render`` gets its frames: a server's stream, a recording, a scene simulated here, or a state file.

Each source is a generator: first the :class:`AtlasLayout`, then
``(tick, atlas, changed tiles or None for all)`` per frame.  Bad files raise
:class:`BadInput`; a server that cannot be reached raises :class:`Unreachable`,
one that refuses raises :class:`Refused`.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncGenerator
from typing import cast


def recording_frames(path: str, frames: int, at: int | None, ticks: int, every: int = 1):
    """A recording's frames from tick ``at`` (default its first) plus ``ticks``, one a tick: the atlas rebuilt from the
    recorded stream as a replay serves it (server/replay/feeder.py), every hash checked; no OpenCL.  Frames ``every``
    ticks apart (at least: a recorder that skipped ticks)."""
    from flatcloud.core.errors import Failure
    from flatcloud.recording.format import open_recording
    from flatcloud.server.replay.feeder import Feeder

    with open_recording(path) as reader:
        feeder = Feeder(reader, "render")
        first = feeder.ticks()[0][0] if at is None else at
        feeder.start(1, first + ticks if at is not None or ticks else None)
        yield feeder.layout
        for n in range(frames):
            if n:
                tick = feeder.tick
                assert tick is not None
                while (feeder.tick or tick) < tick + every and not feeder.ended:
                    feeder.next()
                if (feeder.tick or tick) < tick + every:
                    raise Failure(f"{path}: the recording ends at tick {tick}, before frame {n + 1} of {frames}")
            assert feeder.tick is not None
            yield feeder.tick, feeder.atlas(feeder.tick), None


def state_frames(path: str, frames: int):
    from flatcloud.server.sim.state import load_state_atlas

    layout, atlas, tick = load_state_atlas(path)     # StateError: checked from the headers before reading
    yield layout
    for _ in range(frames):
        yield tick, atlas, None


def scene_frames(path: str, frames: int, ticks: int, every: int = 1):
    from flatcloud.server.sim.pipeline import Pipeline
    from flatcloud.server.sim.scene import load_scene

    scene = load_scene(path)
    yield scene.layout
    pipe = Pipeline(scene)
    pipe.step(ticks)
    for i in range(frames):
        if i:
            pipe.step(every)
        yield pipe.tick, pipe.atlas(), None


def stream_frames(url: str, frames: int, token: str, reconnect: bool = True, codecs=None, on_welcome=None, gl=None, every: int = 1):
    """Frames as the server streams them (``codecs`` offered, default both); blocks the calling thread (runs its own
    event loop).  Only frames that applied with the right hash are yielded: nothing of a failed replica is shown.
    ``on_welcome``, if given, is called with the server's Welcome before the layout is yielded.

    ``gl``, a :class:`~flatcloud.client.gl_cell_replica.GLThread` of this thread's context: cell-codec frames are
    smoothed on its GPU straight into ``gl.renderer_for(layout).density``, and yielded with no tiles to upload
    (``()``; the atlas is the hash-checked read-back).  Without it the NumPy replica smooths."""
    from flatcloud.client.gl_cell_replica import GLCellReplica, GLStreamViewer
    from flatcloud.client.session import DEFAULT_CODECS, StreamViewer, Update
    from flatcloud.client.watch import CONNECTION_ERRORS, unreachable

    if gl is not None:
        viewer: StreamViewer = GLStreamViewer(url, "render", token, reconnect=reconnect, codecs=codecs or DEFAULT_CODECS, gl=gl)
    else:
        viewer = StreamViewer(url, "render", token, reconnect=reconnect, codecs=codecs or DEFAULT_CODECS)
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
        if on_welcome is not None:
            on_welcome(viewer.welcome)
        yield replica.layout
        yield first.tick, replica.atlas, (() if isinstance(replica, GLCellReplica) else None)
        last = first.tick
        for _ in range(frames - 1):
            u, replica = next_update()
            skipped = False
            while u.tick < last + every:                    # a time-lapse: the frames in between are applied, not shown
                u, replica = next_update()
                skipped = True
            last = u.tick
            if isinstance(replica, GLCellReplica):      # already in the renderer's density texture
                yield u.tick, replica.atlas, ()
            else:                                       # after skipped frames their tiles changed too: upload it all
                yield u.tick, replica.atlas, (None if u.kind == "keyframe" or skipped else u.tiles)
    finally:
        with contextlib.suppress(Exception):
            loop.run_until_complete(stream.aclose())
        if isinstance(viewer.replica, GLCellReplica):
            viewer.replica.release()
        # Whatever the connection left running (keep-alive, closing handshake) ends here, not at exit.
        pending = asyncio.all_tasks(loop)
        for task in pending:
            task.cancel()
        with contextlib.suppress(Exception):
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()
