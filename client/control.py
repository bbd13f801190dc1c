"""Changing a running server's weather over the protocol (needs an admin token).

    async with WeatherControl("ws://host:8765", admin_token) as weather:
        await weather.change({"wind": [0, 1, 2]})
        storm = (await weather.change({"add_ellipsoid": {...}})).ellipsoid_id

``flatcloud control URL CHANGE_JSON --token-file FILE`` does one change from a shell.
"""

from __future__ import annotations

import asyncio
import itertools
import json

from websockets.asyncio.client import connect

from flatcloud.proto import limits
from flatcloud.proto import messages as m
from flatcloud.proto.session import Closed, ViewerSession, Violation


class ChangeRefused(RuntimeError):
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
            events = self._session.receive(await asyncio.wait_for(self._ws.recv(), self.timeout))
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
        error = ConnectionError("connection closed")
        try:
            async for data in self._ws:
                for event in self._session.receive(data if isinstance(data, bytes) else b""):
                    if isinstance(event, m.ChangeResult) and event.request_id in self._waiting:
                        self._waiting.pop(event.request_id).set_result(event)
                    elif isinstance(event, (Closed, Violation)):
                        error = ChangeRefused(f"server closed the connection: {event.code.name}: {event.message}")
                await self._flush()
        finally:
            for fut in self._waiting.values():
                if not fut.done():
                    fut.set_exception(error)

    async def change(self, change: dict) -> m.ChangeResult:
        """Apply one change (see WeatherChange in flatcloud.proto); raises ChangeRefused with the server's reason."""
        request_id = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[request_id] = fut
        self._session.change_weather(self.admin_token, request_id, json.dumps(change))
        await self._flush()
        result = await asyncio.wait_for(fut, self.timeout)
        if not result.ok:
            raise ChangeRefused(result.message)
        return result


def add_arguments(p) -> None:
    p.add_argument("url", help="server address")
    p.add_argument("change", help='one change as JSON, e.g. \'{"wind": [0, 1, 2]}\' (see proto/flatcloud.proto, WeatherChange)')
    p.add_argument("--token-file", required=True, help="file holding the admin token (its first line)")
    p.set_defaults(run=run)


def run(args) -> int:
    import sys
    from pathlib import Path

    try:
        token = Path(args.token_file).read_text().splitlines()[0].strip()
        change = json.loads(args.change)
    except (OSError, IndexError) as exc:
        print(f"flatcloud: error: {args.token_file}: cannot read the admin token ({exc})", file=sys.stderr)
        return 2
    except json.JSONDecodeError as exc:
        print(f"flatcloud: error: the change is not JSON: {exc}", file=sys.stderr)
        return 2

    async def go():
        async with WeatherControl(args.url, token) as control:
            return await control.change(change)

    try:
        result = asyncio.run(go())
    except ChangeRefused as exc:
        print(f"flatcloud: error: change refused: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"flatcloud: error: cannot reach {args.url}: {exc}", file=sys.stderr)
        return 3
    extra = f", new ellipsoid id {result.ellipsoid_id}" if result.ellipsoid_id >= 0 else ""
    print(f"applied from tick {result.tick}{extra}")
    return 0
