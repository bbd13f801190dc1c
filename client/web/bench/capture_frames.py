"""Frames for ``decode.mjs``: a keyframe and the deltas after it, as a live server streams them.

    .venv/bin/flatcloud serve server/scenes/sky.toml --port 8765 &
    .venv/bin/python client/web/bench/capture_frames.py ws://127.0.0.1:8765 out/bench/sky.frames --deltas 10

Writes each Frame as u32 length (little-endian) + its bytes, and prints the layout JSON decode.mjs wants.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import struct

from websockets.asyncio.client import connect

from flatcloud.proto import limits
from flatcloud.proto import messages as m
from flatcloud.proto.session import Closed, ViewerSession, Violation


async def capture(url: str, token: str, deltas: int) -> tuple[dict, list[bytes]]:
    session = ViewerSession(token, "capture")
    frames: list[bytes] = []
    layout: dict | None = None
    async with connect(url, compression=None, max_size=limits.MAX_FRAME_BYTES) as ws:
        for out in session.data_to_send():
            await ws.send(out)
        async for message in ws:
            data = message if isinstance(message, bytes) else b""      # text is not the protocol: the session says so
            for event in session.receive(data):
                if isinstance(event, m.Welcome):
                    lay = event.scene.layout
                    layout = {"nx": lay.nx, "ny": lay.ny, "nz": lay.nz, "bits": lay.bits, "cols": lay.cols, "rows": lay.rows}
                elif isinstance(event, m.Keyframe) or (isinstance(event, m.Delta) and frames):
                    frames.append(data)
                elif isinstance(event, (Closed, Violation)):
                    raise SystemExit(f"capture: the server closed the stream: {event.code.name}: {event.message}")
            if len(frames) > deltas and layout is not None:
                return layout, frames
    raise SystemExit("capture: the stream ended early")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("url")
    p.add_argument("out")
    p.add_argument("--token", default="")
    p.add_argument("--deltas", type=int, default=10)
    a = p.parse_args()
    layout, frames = asyncio.run(capture(a.url, a.token, a.deltas))
    with open(a.out, "wb") as f:
        for data in frames:
            f.write(struct.pack("<I", len(data)) + data)
    print(json.dumps(layout))


if __name__ == "__main__":
    main()
