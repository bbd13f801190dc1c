"""Frames for ``decode.mjs``: a scene's keyframe and ten deltas as the server encodes them.

    .venv/bin/python client/web/bench/capture_frames.py server/scenes/sky.toml out/bench/sky.frames --warmup 40

Writes each Frame as u32 length (little-endian) + bytes, and prints the layout JSON decode.mjs wants.
"""

from __future__ import annotations

import argparse
import json
import struct

from flatcloud.server.encoder import DeltaEncoder
from flatcloud.server.pipeline import Pipeline
from flatcloud.server.scene import load_scene


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("out")
    p.add_argument("--warmup", type=int, default=40, help="ticks before the keyframe")
    p.add_argument("--deltas", type=int, default=10)
    a = p.parse_args()
    scene = load_scene(a.scene)
    pipe, enc = Pipeline(scene), DeltaEncoder(scene.layout, 1)
    pipe.step(a.warmup)
    enc.push(pipe.tick, pipe.atlas())
    frames = [enc.frame_for(None).data]
    for _ in range(a.deltas):
        pipe.step()
        frames.append(enc.push(pipe.tick, pipe.atlas()).data)
    with open(a.out, "wb") as f:
        for data in frames:
            f.write(struct.pack("<I", len(data)) + data)
    lay = scene.layout
    print(json.dumps({"nx": lay.nx, "ny": lay.ny, "nz": lay.nz, "bits": lay.bits, "cols": lay.cols, "rows": lay.rows}))


if __name__ == "__main__":
    main()
