"""The daemon's viewer connection: frames from the service's encoders, weather changes applied through the service.

The handshake, budgets and receive loop are :class:`~flatcloud.server.serve.connection.ViewerConnection`'s (its
docstring is the theory of operation); this module adds what only the origin does: the sender that asks the
serving core (:mod:`flatcloud.server.serve.core`) for the viewer's next frames, and weather changes under the admin
tokens.  It knows the service only as the :class:`Origin` protocol, so it imports no service.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Protocol

import websockets

from flatcloud.proto import messages
from flatcloud.server.encode.cell_encoder import CellEncoder
from flatcloud.server.serve import changes
from flatcloud.server.serve.budget import printable
from flatcloud.server.serve.connection import FrameSource, Viewer, ViewerConnection
from flatcloud.server.serve.core import Send

log = logging.getLogger("flatcloud.server")


class Origin(FrameSource, Protocol):
    """What the origin's connections ask of its WeatherService beyond any frame source."""

    @property
    def cells(self) -> CellEncoder | None: ...

    @property
    def tick(self) -> int: ...

    def next_send(self, codec: messages.Codec, baseline: int | None, told: int) -> Send | None: ...

    def prime_cells(self) -> None: ...

    def queue_change(self, kind: str, arg) -> int: ...


class WeatherConnection(ViewerConnection):
    """One viewer of the origin's own weather."""

    def __init__(self, service: Origin, ws, ip: str) -> None:
        super().__init__(service, ws, ip)
        self.origin = service

    async def _welcomed(self, viewer: Viewer) -> None:
        svc = self.origin
        if viewer.codec is messages.Codec.CELLS and svc.cells is not None and svc.cells.newest is None:
            await asyncio.to_thread(svc.prime_cells)       # the first cell-codec viewer: the encoder starts now

    async def _send_loop(self) -> None:
        """The sender task: the only writer to the socket once the viewer is welcomed."""
        svc, viewer = self.origin, self.viewer
        assert viewer is not None, "the sender starts once the viewer is welcomed"
        cells = viewer.codec is messages.Codec.CELLS
        session = viewer.session
        try:
            while await self._woken():
                step = svc.next_send(viewer.codec, viewer.baseline, viewer.scene_tick)
                if step is None:
                    continue
                for first, scene in step.scenes:
                    session.send(messages.SceneUpdate(first, svc.summary(scene, cells)))
                    viewer.scene_tick = first
                enc = step.frame
                if viewer.baseline is not None:
                    viewer.skipped += enc.tick - viewer.baseline - 1    # ticks it never saw one by one
                if enc.base_tick is None:
                    viewer.keyframes_sent += 1
                    if viewer.baseline is not None:
                        log.info("viewer %r fell %d ticks behind its baseline: keyframe", viewer.name, enc.tick - viewer.baseline)
                await self._deliver(enc.data, enc.tick)
        except websockets.ConnectionClosed:
            pass

    def _weather_change(self, req: messages.WeatherChange) -> messages.ChangeResult:
        """A WeatherChange from the protocol: admin token first, then the same table as the API (``changes.py``)."""
        svc, viewer = self.origin, self.viewer
        assert viewer is not None, "changes are read once the viewer is welcomed"

        def refuse(why: str) -> messages.ChangeResult:
            self.logs.info("change refused", "weather change %d from %r refused: %s", req.request_id, viewer.name, printable(why))
            return messages.ChangeResult(req.request_id, False, why)
        if svc.tokens is None or not svc.tokens.admin:
            svc.stats.reject("change_disabled")
            return refuse("weather changes over the protocol are disabled (no admin tokens configured)")
        if not svc.tokens.may_change(req.admin_token):
            svc.stats.reject("wrong_admin_token")
            return refuse("wrong admin token")
        try:
            kind, arg = changes.parse(req.change)
            new_id = svc.queue_change(kind, arg)
        except changes.CHANGE_ERRORS as exc:
            return refuse(str(exc).strip("'\""))
        self.logs.info("change", "weather change %d from %r: %s", req.request_id, viewer.name, printable(str(kind)))
        return messages.ChangeResult(req.request_id, True, "", new_id, svc.tick + 1)
