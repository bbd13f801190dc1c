"""Frames for ``decode.mjs``: the Welcome, a keyframe and the deltas after it, as a live server streams them.

    .venv/bin/flatcloud serve server/scenes/sky.toml --port 8765 &
    .venv/bin/python client/web/bench/capture_frames.py ws://127.0.0.1:8765 out/bench/sky-cells.frames --codec cells --deltas 20

Writes each Frame as u32 length (little-endian) + its bytes, the Welcome first (decode.mjs reads the
layout, the codec and the cell settings from it), then the keyframe and the deltas of the codec asked for.
"""

from __future__ import annotations

import argparse
import asyncio
import struct

from websockets.asyncio.client import connect

from flatcloud.client.cell_replica import max_frame_bytes as cell_max_frame
from flatcloud.proto import limits
from flatcloud.proto.delta import atlas_bytes
from flatcloud.proto import messages
from flatcloud.proto.session import Closed, ViewerSession, Violation

CODECS = {"atlas": messages.Codec.ATLAS, "cells": messages.Codec.CELLS}


async def capture(url: str, token: str, deltas: int, codec: str) -> list[bytes]:
    session = ViewerSession(token, "capture", codecs=(CODECS[codec],))
    frames: list[bytes] = []
    async with connect(url, compression=None, max_size=None) as ws:
        for out in session.data_to_send():
            await ws.send(out)
        async for message in ws:
            data = message if isinstance(message, bytes) else b""      # text is not the protocol: the session says so
            for event in session.receive(data):
                if isinstance(event, messages.Welcome):
                    frames.append(data)
                    lay = event.scene.layout          # as client/session.py: the frames this atlas may need
                    session.max_frame = max(limits.max_frame_bytes(atlas_bytes(lay)), cell_max_frame((lay.nz, lay.ny, lay.nx)))
                elif isinstance(event, (messages.Keyframe, messages.CellKeyframe)) and len(frames) == 1:
                    frames.append(data)
                elif isinstance(event, (messages.Delta, messages.CellDelta, messages.SceneUpdate)) and len(frames) > 1:
                    frames.append(data)
                elif isinstance(event, (Closed, Violation)):
                    raise SystemExit(f"capture: the server closed the stream: {event.code.name}: {event.message}")
            if len(frames) > deltas + 1:
                return frames
    raise SystemExit("capture: the stream ended early")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("url")
    p.add_argument("out")
    p.add_argument("--token", default="")
    p.add_argument("--deltas", type=int, default=10)
    p.add_argument("--codec", choices=sorted(CODECS), default="atlas")
    a = p.parse_args()
    frames = asyncio.run(capture(a.url, a.token, a.deltas, a.codec))
    with open(a.out, "wb") as f:
        for data in frames:
            f.write(struct.pack("<I", len(data)) + data)
    print(f"{len(frames)} frames ({sum(map(len, frames[2:])) / max(1, len(frames) - 2):.0f} B per delta) -> {a.out}")


if __name__ == "__main__":
    main()
