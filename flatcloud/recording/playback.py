"""A recording read as a viewer reads its stream (``flatcloud watch FILE.mcap``): the frames applied in order to a
replica, every hash checked, one :class:`~flatcloud.client.session.Update` each."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.replica import AtlasReplica
from flatcloud.client.session import Update
from flatcloud.proto import messages
from flatcloud.recording.format import STREAM, Reader



@dataclass
class Playback:
    """What a viewer of the file holds: the Welcome, the scene told last and the replica (as a StreamViewer has them)."""

    welcome: messages.Welcome | None = None
    scene: messages.SceneSummary | None = None
    replica: AtlasReplica | CellReplica | None = None
    resyncs: int = 0
    reconnects: int = 0              # Welcomes after the first: the recorded origin restarted


def updates(reader: Reader, into: Playback) -> Iterator[Update]:
    """The recording's stream applied frame by frame; a frame that fails leaves the replica invalid until a keyframe."""
    for entry in reader.entries():
        msg = entry.message
        if entry.channel != STREAM:
            continue
        if isinstance(msg, messages.Welcome):
            into.reconnects += into.welcome is not None
            into.welcome, into.scene = msg, msg.scene
            cells = msg.codec is messages.Codec.CELLS
            into.replica = CellReplica(msg.scene.layout, msg.scene) if cells else AtlasReplica(msg.scene.layout)
        elif isinstance(msg, messages.SceneUpdate):
            into.scene = msg.scene
            if isinstance(into.replica, CellReplica):
                into.replica.scene_update(msg.tick, msg.scene)
        elif isinstance(msg, messages.FRAME_MESSAGES) and into.replica is not None:
            replica = into.replica
            try:
                applied = apply(replica, msg)
            except (messages.ProtocolError, ValueError):
                replica.valid = False
                into.resyncs += 1
                continue
            into.resyncs += not applied.hash_ok
            codec = "cells" if isinstance(replica, CellReplica) else "atlas"
            yield Update(applied.tick, applied.kind, len(entry.data), replica.raw_bytes, float("nan"), applied.hash_ok,
                         applied.tiles, codec)


def apply(replica: AtlasReplica | CellReplica, frame):
    """``replica.apply(frame)``, refusing (ValueError) a frame of the other codec: a file may mix them, a stream may not."""
    if isinstance(replica, CellReplica) and isinstance(frame, (messages.CellKeyframe, messages.CellDelta)):
        return replica.apply(frame)
    if isinstance(replica, AtlasReplica) and isinstance(frame, (messages.Keyframe, messages.Delta)):
        return replica.apply(frame)
    raise ValueError(f"a {type(frame).__name__} in a stream of the {'cell' if isinstance(replica, CellReplica) else 'atlas'} codec")
