"""``flatcloud control URL CHANGE_JSON --token-file FILE``: one weather change from a shell (admin token)."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from flatcloud.core.errors import BadInput


def add_arguments(p) -> None:
    p.add_argument("url", help="server address")
    p.add_argument("change", help='one change as JSON, e.g. \'{"wind": [0, 1, 2]}\' (see proto/flatcloud.proto, WeatherChange)')
    p.add_argument("--token-file", required=True, help="file holding the admin token (its first line)")


def read_token(path: str) -> str:
    try:
        token = Path(path).read_text().splitlines()[0].strip()
    except (OSError, IndexError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path}: cannot read the admin token ({exc or 'the file is empty'})") from None
    if not token:
        raise BadInput(f"{path}: the first line holds no admin token")
    return token


def run(args) -> int:
    from flatcloud.client.control import WeatherControl
    from flatcloud.client.watch import CONNECTION_ERRORS, unreachable

    from flatcloud.commands.args import server_urls

    server_urls(args.url)
    token = read_token(args.token_file)
    try:
        change = json.loads(args.change)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise BadInput(f"the change is not JSON: {exc}") from None
    if not isinstance(change, dict):
        raise BadInput(f"the change must be a JSON object, e.g. '{{\"wind\": [0, 1, 2]}}', got {args.change[:40]!r}")

    async def go():
        async with WeatherControl(args.url, token) as control:
            return await control.change(change)

    try:
        result = asyncio.run(go())
    except CONNECTION_ERRORS as exc:
        raise unreachable(args.url, exc) from None
    extra = f", new ellipsoid id {result.ellipsoid_id}" if result.ellipsoid_id >= 0 else ""
    print(f"applied from tick {result.tick}{extra}")
    return 0
