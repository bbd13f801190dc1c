"""``flatcloud record``: a headless viewer that writes the stream it receives to a recording (format.py).

The recorder is a :class:`~flatcloud.client.session.StreamViewer` (cells where the origin offers them, else the
atlas) with a tap: every Welcome, SceneUpdate and frame goes into the file as it arrives.  Every
``keyframe_every`` ticks it writes a seek point, a keyframe of the tick just applied, made from its own replica:

* atlas codec: the replica's atlas, as the server's keyframe would carry it;
* cell codec without spread smoothing: the smoothing window's planes from the replica's history (any wind
  shifts decode exactly); checked by rebuilding the atlas from it before it is written;
* cell codec with spread smoothing (whose keyframe also carries the spread state the viewer does not keep): it
  asks the server for one (KeyframeRequest, far inside the budget of one a second).

Every keyframe the server sends (the join, a resync) is a seek point too.  Chunks close at least every second,
so a recorder that is killed leaves a file readable up to a second before.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import AsyncGenerator
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from flatcloud.client.cell_replica import CellReplica
from flatcloud.client.replica import AtlasReplica
from flatcloud.client.session import DEFAULT_CODECS, StreamViewer, Update
from flatcloud.client.watch import reached
from flatcloud.proto import messages
from flatcloud.proto.cells import CellCompressor
from flatcloud.proto.delta import Compressor, atlas_hash
from flatcloud.recording.format import FLUSH_EVERY_S, Writer, seek_interval

log = logging.getLogger("flatcloud.record")



@dataclass
class Recorded:
    """What a recording run wrote."""

    first: int | None = None
    last: int | None = None
    frames: int = 0
    seek_points: int = 0
    own_keyframes: int = 0
    file_bytes: int = 0
    hash_mismatches: int = 0
    codec: str = ""


def own_keyframe(replica: AtlasReplica | CellReplica) -> messages.Keyframe | messages.CellKeyframe | None:
    """A keyframe of the replica's tick made from the replica alone (None: a cell replica with spread smoothing)."""
    assert replica.tick is not None and replica.valid
    if isinstance(replica, AtlasReplica):
        return messages.Keyframe(replica.tick, Compressor().keyframe(replica.atlas), atlas_hash(replica.atlas))
    history, tick = replica.history, replica.tick
    rule = replica.rule_at(tick)
    if history is None or rule.spread > 1:
        return None
    planes = list(history.history)[:rule.frames]
    shifts = [rule.shifts(tick - 1 - i).tolist() for i in range(len(planes) - 1)]
    payload = CellCompressor().keyframe(planes, shifts, replica.layout.nx, None)
    key = messages.CellKeyframe(tick, payload, atlas_hash(replica.atlas))
    check = CellReplica(replica.layout, _summary_with(replica, tick))
    return key if check.apply(key).hash_ok else None


def _summary_with(replica: CellReplica, tick: int) -> messages.SceneSummary:
    """A scene summary whose cell settings and effects are those in force at ``tick`` (for the keyframe's check)."""
    settings, effects = replica.weather_at(tick)
    layout = replica.layout
    return messages.SceneSummary(layout, 1.0, effects, cells=settings)     # the rate plays no part in a replica


class Recorder:
    """Write what ``viewer`` receives to ``writer``; :meth:`applied` after each update the viewer yields."""

    def __init__(self, writer: Writer, keyframe_every: int | None) -> None:
        self.writer, self.keyframe_every = writer, keyframe_every
        self.stats = Recorded()
        self.viewer: StreamViewer | None = None
        self._scene: bytes | None = None             # the SceneUpdate of the weather in force (a seek point's first message)
        self._welcome_scene: messages.SceneSummary | None = None
        self._last_frame: tuple[messages.Message, bytes] | None = None
        self._last_seek: int | None = None
        self._asked = False
        self._flushed = time.monotonic()

    def tap(self, data: bytes, t_ns: int) -> None:
        try:
            msg = messages.decode(data)
        except messages.ProtocolError:
            return                                   # the session refuses it and says why; nothing to record
        if isinstance(msg, messages.Welcome):
            self._welcome_scene, self._scene, self._last_seek = msg.scene, None, None
        elif isinstance(msg, messages.SceneUpdate):
            self._scene = data
        elif isinstance(msg, messages.FRAME_MESSAGES):
            self._last_frame = (msg, data)
            if self._scene is None and self._welcome_scene is not None:      # the Welcome's weather, from the join on
                self._scene = messages.encode(messages.SceneUpdate(msg.tick, self._welcome_scene))
        else:
            return
        self.writer.stream(data, msg, t_ns)
        now = time.monotonic()
        if now - self._flushed >= FLUSH_EVERY_S:
            self.writer.flush()
            self._flushed = now

    def applied(self, u: Update) -> None:
        """The viewer applied a frame: count it, and write a seek point when one is due."""
        st, viewer = self.stats, self.viewer
        assert viewer is not None and viewer.replica is not None
        st.first = u.tick if st.first is None else st.first
        st.last, st.frames, st.codec = u.tick, st.frames + 1, u.codec
        if not u.hash_ok:
            st.hash_mismatches += 1
            return
        replica, scene = viewer.replica, self._scene
        if scene is None or self._last_frame is None or not replica.valid:
            return
        data = self._last_frame[1]
        if u.kind == "keyframe":                    # the server's own keyframe: a seek point as it is
            self._seek(scene, data, u.tick)
            return
        every = self.keyframe_every or seek_interval(viewer.scene.tick_hz if viewer.scene else 20.0)
        if self._last_seek is not None and u.tick - self._last_seek < every:
            return
        key = own_keyframe(replica)
        if key is None:
            if not self._asked:                     # spread smoothing: the server's keyframe becomes the point
                viewer.request_keyframe("recorder seek point")
                self._asked = True
            return
        st.own_keyframes += 1
        self._seek(scene, messages.encode(key), u.tick)

    def _seek(self, scene: bytes, keyframe: bytes, tick: int) -> None:
        self.writer.seek_point(scene, keyframe, tick)
        self._last_seek, self._asked = tick, False
        self.stats.seek_points += 1
        self._flushed = time.monotonic()


async def record(url, out: str | Path, *, ticks: int | None = None, until: int | None = None, keyframe_every: int | None = None,
                 token: str = "", codecs=DEFAULT_CODECS, name: str = "record", reconnect: bool = True) -> Recorded:
    """Record ``url``'s stream to ``out`` until ``ticks`` past the first frame or tick ``until`` (else until cancelled).

    The file is written in place, so a killed recorder leaves what it had; a run that recorded no frame removes it."""
    path = Path(out)
    source = ",".join(url) if isinstance(url, (list, tuple)) else str(url)
    codec = "cells" if messages.Codec.CELLS in codecs else "atlas"
    rec: Recorder | None = None
    try:
        with open(path, "wb") as f:
            writer = Writer(f, source, codec, keyframe_every or 0)
            rec = Recorder(writer, keyframe_every)
            viewer = rec.viewer = StreamViewer(url, name, token, reconnect=reconnect, codecs=codecs, tap=rec.tap)
            try:
                async with contextlib.aclosing(cast(AsyncGenerator[Update, None], viewer.updates())) as stream:
                    async for u in stream:
                        rec.applied(u)
                        first = rec.stats.first
                        assert first is not None
                        if reached(u.tick, first, ticks, until):
                            break
            finally:
                if rec.stats.frames:
                    writer.finish()                   # an interrupted run still closes its file properly
                rec.stats.file_bytes = f.tell()
    finally:
        if rec is None or not rec.stats.frames:      # nothing recorded: no file left behind
            path.unlink(missing_ok=True)
    return rec.stats
