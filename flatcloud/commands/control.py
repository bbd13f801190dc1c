"""``flatcloud control URL CHANGE_JSON --token-file FILE``: one weather change from a shell (admin token); a replay's
``pause``, ``resume`` or ``seek:TICK`` in place of the change."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from flatcloud.core.errors import BadInput


def add_arguments(p) -> None:
    p.add_argument("url", help="server address")
    p.add_argument("change", help='one change as JSON, e.g. \'{"wind": [0, 1, 2]}\' (see proto/flatcloud.proto, WeatherChange); '
                   'to a replay: pause, resume or seek:TICK')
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
    replay = replay_action(args.change)
    change = None if replay is not None else change_of(args.change)

    async def go():
        async with WeatherControl(args.url, token) as control:
            return await (control.replay(*replay) if replay is not None else control.change(change))

    try:
        result = asyncio.run(go())
    except CONNECTION_ERRORS as exc:
        raise unreachable(args.url, exc) from None
    if replay is not None:
        print(f"replay {replay[0].name.lower()}: at tick {result.tick}")
    else:
        extra = f", new ellipsoid id {result.ellipsoid_id}" if result.ellipsoid_id >= 0 else ""
        print(f"applied from tick {result.tick}{extra}")
    return 0


def change_of(text: str) -> dict:
    """A WeatherChange's JSON object (BadInput: not JSON, or not an object)."""
    try:
        change = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise BadInput(f"the change is not JSON: {exc}") from None
    if not isinstance(change, dict):
        raise BadInput(f"the change must be a JSON object, e.g. '{{\"wind\": [0, 1, 2]}}', got {text[:40]!r}")
    return change


def replay_action(text: str):
    """``pause``, ``resume`` or ``seek:TICK`` as (ReplayAction, tick); None for anything else (a weather change)."""
    from flatcloud.proto.messages import ReplayAction

    if text in ("pause", "resume"):
        return ReplayAction[text.upper()], 0
    if text.startswith("seek:"):
        try:
            tick = int(text[5:])
        except ValueError:
            raise BadInput(f"seek:TICK needs a tick, got {text!r}") from None
        if not 0 <= tick < 1 << 62:
            raise BadInput(f"seek:{tick}: the tick is out of range")
        return ReplayAction.SEEK, tick
    return None
