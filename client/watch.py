"""A headless viewer's library parts: the errors that mean "could not reach the server", and writing the replica.

:mod:`flatcloud.commands.watch` (``flatcloud watch URL``) prints the stream
and exits; this module raises.
"""

from __future__ import annotations

import numpy as np
import websockets

from flatcloud.client.session import StreamViewer
from flatcloud.core.errors import Unreachable

#: What a dropped or refused connection raises (a closed port, a failed handshake, a timeout).
CONNECTION_ERRORS = (OSError, websockets.InvalidHandshake, websockets.ConnectionClosed, TimeoutError)


def reached(tick: int, first: int, ticks: int | None, until: int | None) -> bool:
    """Whether a viewer that got its first frame at ``first`` and is now at ``tick`` is done: ``ticks`` past the first
    frame (counted from the join, not from tick 0), or tick ``until`` (``watch``, ``record`` and the tests' helpers)."""
    return (ticks is not None and tick - first >= ticks) or (until is not None and tick >= until)


def unreachable(url: str, exc: BaseException) -> Unreachable:
    """The :class:`Unreachable` error for ``exc`` raised while talking to ``url``."""
    return Unreachable(f"cannot reach {url}: {exc or type(exc).__name__}")


def save_replica(path: str, viewer: StreamViewer) -> None:
    from flatcloud.core.files import atomic_write

    replica, scene = viewer.replica, viewer.scene
    if replica is None or scene is None or replica.tick is None:
        raise ValueError("no frame was received: there is no replica to save")
    layout, tick = replica.layout, replica.tick
    density = layout.unpack(replica.atlas).astype(np.float32) / np.float32(layout.max_value)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, atlas=replica.atlas, tick=np.int64(tick), seed=np.uint64(scene.seed), density=density)

    atomic_write(path, write)
