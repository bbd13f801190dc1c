"""The cell-codec viewer under ``flatcloud conformance``: frames in on stdin, one answer a frame on stdout.

``python -m flatcloud.client.conformance`` is flatcloud's own viewer in the
conformance harness's terms (proto/README.md, "Conformance"), the reference a
third-party viewer is held to:

* stdin: frames, each a 4-byte big-endian length and then the Frame bytes;
* stdout, one line per frame: ``welcome`` for a Welcome (it starts a new
  replica, as a new connection does), ``scene TICK`` for a SceneUpdate,
  ``TICK HASH`` for a CellKeyframe or CellDelta it applied (HASH: the hex
  BLAKE2b-128 of the atlas it computed, whether or not it matches the
  frame's), ``refused REASON`` for one it refused, ``ignored`` for anything
  else.

It ends at the end of stdin.
"""

from __future__ import annotations

import struct
import sys
from typing import BinaryIO, TextIO

from flatcloud.client.cell_replica import CellReplica
from flatcloud.proto import messages
from flatcloud.proto.delta import atlas_hash


def answer(replica: CellReplica | None, msg) -> tuple[CellReplica | None, str]:
    """The replica after ``msg`` and the line that answers it."""
    if isinstance(msg, messages.Welcome):
        return CellReplica(msg.scene.layout, msg.scene), "welcome"
    if isinstance(msg, messages.SceneUpdate):
        if replica is None:
            return None, "refused a SceneUpdate before any Welcome"
        try:
            replica.scene_update(msg.tick, msg.scene)
        except messages.ProtocolError as exc:
            return replica, f"refused {exc.message}"
        return replica, f"scene {msg.tick}"
    if isinstance(msg, (messages.CellKeyframe, messages.CellDelta)):
        if replica is None:
            return None, "refused a frame before any Welcome"
        try:
            replica.apply(msg)
        except (messages.ProtocolError, ValueError) as exc:
            return replica, "refused " + " ".join(str(exc).split())[:200]
        return replica, f"{msg.tick} {atlas_hash(replica.atlas).hex()}"
    return replica, "ignored"


def serve(stdin: BinaryIO, stdout: TextIO) -> None:
    replica: CellReplica | None = None
    while True:
        head = stdin.read(4)
        if len(head) < 4:
            return
        (size,) = struct.unpack(">I", head)
        data = stdin.read(size)
        try:
            msg = messages.decode(data, len(data) + 1)
        except messages.ProtocolError as exc:
            line = f"refused {exc.message}"
        else:
            replica, line = answer(replica, msg)
        stdout.write(line + "\n")
        stdout.flush()


if __name__ == "__main__":
    serve(sys.stdin.buffer, sys.stdout)
