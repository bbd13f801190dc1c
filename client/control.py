"""Changing a running server's weather over the protocol (needs an admin token).

    async with WeatherControl("ws://host:8765", admin_token) as weather:
        await weather.change({"wind": [0, 1, 2]})
        storm = (await weather.change({"add_ellipsoid": {...}})).ellipsoid_id

``flatcloud control URL CHANGE_JSON --token-file FILE`` (flatcloud.commands.control) does one change from a shell.
"""

from __future__ import annotations

import asyncio
import itertools
import json

from websockets.asyncio.client import connect

from flatcloud.core.errors import Refused
from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.proto.session import Closed, Event, ViewerSession, Violation


class ChangeRefused(Refused):
    """The server did not apply a change; the message says why."""


class WeatherControl:
    def __init__(self, url: str, admin_token: str, name: str = "control", timeout: float = 10.0) -> None:
        self.url, self.admin_token, self.name, self.timeout = url, admin_token, name, timeout
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future] = {}

    async def __aenter__(self) -> "WeatherControl":
        self._session = ViewerSession(self.admin_token, self.name)
        self._ws = await connect(self.url, compression=None, max_size=limits.MAX_FRAME_BYTES, open_timeout=self.timeout)
        await self._flush()
        while self._session.welcome is None:                # changes are sent once welcomed
            data = await asyncio.wait_for(self._ws.recv(), self.timeout)
            if isinstance(data, str):                       # what receive() answers a text message
                events: list[Event] = [self._session.close_with(messages.ErrorCode.BAD_FRAME, "frames are binary messages")]
            else:
                events = self._session.receive(data)
            for event in events:
                if isinstance(event, (Closed, Violation)):
                    await self._ws.close()
                    raise ChangeRefused(f"server refused the connection: {event.code.name}: {event.message}")
        self._reader = asyncio.create_task(self._read())
        return self

    async def __aexit__(self, *exc) -> None:
        self._reader.cancel()
        await asyncio.gather(self._reader, return_exceptions=True)
        await self._ws.close()

    async def _flush(self) -> None:
        for data in self._session.data_to_send():
            await self._ws.send(data)

    async def _read(self) -> None:
        """Keeps reading (the stream's frames are dropped: this connection only controls)."""
        error: Exception = ConnectionError("connection closed")
        try:
            async for data in self._ws:
                for event in self._session.receive(data if isinstance(data, bytes) else b""):
                    if isinstance(event, messages.ChangeResult) and event.request_id in self._waiting:
                        self._waiting.pop(event.request_id).set_result(event)
                    elif isinstance(event, (Closed, Violation)):
                        error = ChangeRefused(f"server closed the connection: {event.code.name}: {event.message}")
                await self._flush()
        finally:
            for fut in self._waiting.values():
                if not fut.done():
                    fut.set_exception(error)

    async def change(self, change: dict) -> messages.ChangeResult:
        """Apply one change (see WeatherChange in flatcloud.proto); raises ChangeRefused with the server's reason."""
        return await self._ask(lambda request_id: self._session.change_weather(self.admin_token, request_id, json.dumps(change)))

    async def replay(self, action: messages.ReplayAction, tick: int = 0) -> messages.ChangeResult:
        """Pause, resume or seek a replay (ReplayControl in flatcloud.proto); raises ChangeRefused with the server's reason."""
        return await self._ask(lambda request_id: self._session.control_replay(self.admin_token, request_id, action, tick))

    async def _ask(self, send) -> messages.ChangeResult:
        request_id = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[request_id] = fut
        send(request_id)
        await self._flush()
        result = await asyncio.wait_for(fut, self.timeout)
        if not result.ok:
            raise ChangeRefused(result.message)
        return result

