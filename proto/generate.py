"""Regenerate ``flatcloud_pb2.py`` from ``flatcloud.proto`` (needs the ``dev`` extra: grpcio-tools),
and the test vectors ``vectors/frames.json`` from the messages below.

    python proto/generate.py            # flatcloud_pb2.py
    python proto/generate.py vectors    # vectors/frames.json

Both outputs are committed so that installing flatcloud needs no protobuf
compiler; ``tests/proto/test_proto_messages.py`` fails when either is stale.

The vectors give each message by the schema's own names (``flatcloud.proto``):
field names as written there, enum values by their names, ``bytes`` as
``{"hex": ...}``, every field present (proto3 defaults included).
:func:`fields` and :func:`from_fields` convert between that form and the
generated messages, using the schema's descriptors only.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
VECTORS = HERE / "vectors" / "frames.json"


def generate(out_dir: Path) -> Path:
    from grpc_tools import protoc

    code = protoc.main(["protoc", f"-I{HERE}", f"--python_out={out_dir}", str(HERE / "flatcloud.proto")])
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code}")
    return out_dir / "flatcloud_pb2.py"


def fields(msg) -> dict:
    """A generated message as the vectors write it: the schema's field names, enum names, bytes as hex."""
    from google.protobuf.descriptor import FieldDescriptor as F

    def value(fd, v):
        if fd.type == F.TYPE_MESSAGE:
            return fields(v)
        if fd.type == F.TYPE_BYTES:
            return {"hex": bytes(v).hex()}
        if fd.type == F.TYPE_ENUM:
            known = fd.enum_type.values_by_number.get(v)
            return known.name if known else v
        if fd.type in (F.TYPE_FLOAT, F.TYPE_DOUBLE):
            return float(v)
        return v

    out = {}
    for fd in msg.DESCRIPTOR.fields:
        if fd.type == F.TYPE_MESSAGE and not fd.is_repeated and not msg.HasField(fd.name):
            continue            # an absent sub-message (a SceneSummary's cells for atlas viewers) is left out
        v = getattr(msg, fd.name)
        out[fd.name] = [value(fd, x) for x in v] if fd.is_repeated else value(fd, v)
    return out


def from_fields(cls, values: dict):
    """The generated message of type ``cls`` that :func:`fields` writes as ``values``; KeyError names an unknown field."""
    from google.protobuf.descriptor import FieldDescriptor as F

    msg = cls()
    for name, v in values.items():
        fd = cls.DESCRIPTOR.fields_by_name[name]
        if fd.type == F.TYPE_MESSAGE:
            getattr(msg, name).CopyFrom(from_fields(type(getattr(msg, name)), v))
            continue
        conv = {F.TYPE_BYTES: lambda x: bytes.fromhex(x["hex"]),
                F.TYPE_ENUM: lambda x: fd.enum_type.values_by_name[x].number if isinstance(x, str) else x}.get(fd.type, lambda x: x)
        if fd.is_repeated:
            getattr(msg, name).extend(conv(x) for x in v)
        else:
            setattr(msg, name, conv(v))
    return msg


def vector_messages():
    """(name, message) of every vector, and the atlas pair the keyframe and delta vectors carry."""
    import numpy as np

    from flatcloud.proto import messages
    from flatcloud.proto.atlas import AtlasLayout
    from flatcloud.proto.delta import Compressor, atlas_hash

    layout = AtlasLayout(4, 2, 3, 8)
    base = np.zeros(layout.shape, np.uint8)
    new = base.copy()
    new[0:2, 4:8] = [[1, 2, 3, 4], [5, 6, 7, 255]]          # tile 1
    z = Compressor(1)
    tiles, diffs = z.delta(base, new, layout)
    h = atlas_hash(new)
    tiny = dict(layout=layout, seed=7, name="tiny")
    wire_messages = [
        ("hello", messages.Hello(1, "secret", "viewer-a")),
        ("hello_no_token", messages.Hello(1, "", "")),
        ("welcome", messages.Welcome(messages.SceneSummary(tick_hz=20.0, effects=("growth", "wind"), light=messages.Light((0.0, 0.6, 0.8), 0.9, 80.0), **tiny),
                              42, "flatcloud 0.1.0", 1)),
        ("keyframe", messages.Keyframe(3, z.keyframe(new), h, 1700000000000000)),
        ("delta", messages.Delta(2, 3, tiles, diffs, h, 1700000000050000)),
        ("delta_empty", messages.Delta(3, 4, (), z.delta(new, new, layout)[1], h, 0)),
        ("error", messages.Error(messages.ErrorCode.UNAUTHORIZED, "wrong or missing token")),
        ("ping", messages.Ping(99, 1700000000000000)),
        ("pong", messages.Pong(99, 1700000000000000)),
        ("keyframe_request", messages.KeyframeRequest("hash mismatch")),
        ("scene_update", messages.SceneUpdate(10, messages.SceneSummary(tick_hz=10.0, effects=("smoothing",), light=messages.Light((0.0, 0.0, 1.0), 0.9, 80.0), **tiny))),
        ("weather_change", messages.WeatherChange("admin-secret", 7, '{"wind": [0, 1, 2]}')),
        ("change_result", messages.ChangeResult(7, True, "", -1, 120)),
        ("replay_control", messages.ReplayControl("admin-secret", 8, messages.ReplayAction.SEEK, 400)),
    ]
    return wire_messages + cell_vector_messages(), layout, base, new


def cell_vector_messages():
    """The cell codec's vectors (README.md, "Cell codec stream"): a viewer's Hello listing codecs, the Welcome that
    picks the cell codec, keyframes and deltas of several ticks on an 8-bit and a 16-bit grid (several tiles, wind,
    spread smoothing on the 16-bit one), a CellDelta carrying two steps, and a SceneUpdate changing the wind."""
    from dataclasses import replace

    from flatcloud.proto import messages
    from flatcloud.proto.cell_stream import StepRule
    from flatcloud.proto.cells import CellCompressor
    from flatcloud.proto.delta import atlas_hash

    out = [("hello_codecs", messages.Hello(1, "", "viewer-c", (messages.Codec.CELLS, messages.Codec.ATLAS)))]
    for bits, smoothing, spread in ((8, ("box", 1, 2), 1), (16, ("gaussian", 1, 2), 2)):
        run = cell_run(bits, smoothing, spread)
        name = f"{bits}bit"
        summary = run["summary"]
        out.append((f"welcome_cells_{name}", messages.Welcome(summary, 43, "flatcloud 0.1.0", 1, messages.Codec.CELLS)))
        z = CellCompressor(1)
        t0, planes = run["keyframe_tick"], run["planes"]
        out.append((f"cell_keyframe_{name}", messages.CellKeyframe(t0, z.keyframe(*run["window"], summary.layout.nx, run["spread_state"]),
                                                           atlas_hash(run["atlases"][t0]), 1700000000000000)))
        rule = StepRule.of(summary.cells, summary.effects, summary.layout.nz)
        from flatcloud.proto.cells import shift_plane
        steps = {t: z.delta(shift_plane(planes[t - 1], rule.shifts(t - 1).tolist(), summary.layout.nx), planes[t], summary.layout.nx)
                 for t in range(t0 + 1, t0 + 4)}
        out.append((f"cell_delta_{name}", messages.CellDelta(t0, t0 + 1, (steps[t0 + 1],), atlas_hash(run["atlases"][t0 + 1]), 1700000000050000)))
        # the same step in each payload method (the server sends the smallest; a viewer must decode all four)
        shifted = shift_plane(planes[t0], rule.shifts(t0).tolist(), summary.layout.nx)
        for method, payload in sorted(z.delta_payloads(shifted, planes[t0 + 1], summary.layout.nx).items()):
            out.append((f"cell_delta_{name}_{method.name.lower()}",
                        messages.CellDelta(t0, t0 + 1, (payload,), atlas_hash(run["atlases"][t0 + 1]), 1700000000050000)))
        out.append((f"cell_delta_{name}_two_steps", messages.CellDelta(t0 + 1, t0 + 3, (steps[t0 + 2], steps[t0 + 3]),
                                                                atlas_hash(run["atlases"][t0 + 3]), 1700000000150000)))
    out.append(("scene_update_cells", messages.SceneUpdate(12, replace(summary, cells=replace(summary.cells, wind=(1.0, -0.5))))))
    out += restart_vector_messages() + smoothing_off_vector_messages()
    return out


def restart_vector_messages():
    """A smoothing change inside a multi-step delta: on the 8-bit stream (box r1 f2) after its delta to 8, a
    SceneUpdate at 9 switches the kernel to gaussian, and one CellDelta carries 8 -> 9 -> 10: the viewer must
    restart its history at 8 (the plane of 8 at every age) before it pushes 9, then 10 (README.md, Smoothing restart)."""
    from dataclasses import replace

    from flatcloud.proto import bitplanes
    from flatcloud.proto import messages
    from flatcloud.proto.cell_stream import StepRule
    from flatcloud.proto.cells import CellCompressor, shift_plane
    from flatcloud.proto.delta import atlas_hash
    from flatcloud.proto.smoothing import SmoothingHistory

    run = cell_run(8, ("box", 1, 2), 1)
    summary, planes, layout = run["summary"], run["planes"], run["summary"].layout
    changed = replace(summary, cells=replace(summary.cells, kernel="gaussian"))
    rule = StepRule.of(changed.cells, changed.effects, layout.nz)
    history = SmoothingHistory(rule.smoothing, bitplanes.unpack(planes[8], layout.nx), 8)
    for t in (9, 10):
        history.push(bitplanes.unpack(planes[t], layout.nx), t)
    z = CellCompressor(1)
    steps = tuple(z.delta(shift_plane(planes[t - 1], rule.shifts(t - 1).tolist(), layout.nx), planes[t], layout.nx) for t in (9, 10))
    return [("scene_update_cells_restart", messages.SceneUpdate(9, changed)),
            ("cell_delta_8bit_restart_inside", messages.CellDelta(8, 10, steps, atlas_hash(history.atlas(layout)), 1700000000150000))]


def smoothing_off_vector_messages():
    """A scene without the smoothing effect (its settings still sent, spread 2 among them): the keyframe is one plane
    with flags 0, and the atlas is cld x max."""
    from dataclasses import replace

    from flatcloud.proto import bitplanes
    from flatcloud.proto import messages
    from flatcloud.proto.cell_stream import StepRule
    from flatcloud.proto.cells import CellCompressor, shift_plane
    from flatcloud.proto.delta import atlas_hash
    from flatcloud.proto.smoothing import SmoothingHistory

    run = cell_run(8, ("box", 1, 2), 1)
    base, planes = run["summary"], run["planes"]
    summary = replace(base, effects=("growth", "wind"), cells=replace(base.cells, spread=2))
    layout = summary.layout
    rule = StepRule.of(summary.cells, summary.effects, layout.nz)
    assert rule.smoothing is None

    def atlas(t):
        return SmoothingHistory(None, bitplanes.unpack(planes[t], layout.nx), t).atlas(layout)
    z = CellCompressor(1)
    step = z.delta(shift_plane(planes[7], rule.shifts(7).tolist(), layout.nx), planes[8], layout.nx)
    return [("welcome_cells_no_smoothing", messages.Welcome(summary, 44, "flatcloud 0.1.0", 1, messages.Codec.CELLS)),
            ("cell_keyframe_no_smoothing", messages.CellKeyframe(7, z.keyframe([planes[7]], [], layout.nx, None), atlas_hash(atlas(7)), 1700000000000000)),
            ("cell_delta_no_smoothing", messages.CellDelta(7, 8, (step,), atlas_hash(atlas(8)), 1700000000050000))]


def refused_cell_frames() -> list[dict]:
    """Frames a viewer must refuse, each after the 8-bit stream's keyframe at tick 7 (README.md, "A failed frame"):
    its name, bytes, why, and whether the refusal depends on the viewer's own plane (then it must not close)."""
    import struct

    import zstandard

    from flatcloud.proto import bitplanes
    from flatcloud.proto import messages
    from flatcloud.proto.cell_stream import StepRule
    from flatcloud.proto.cells import CellCompressor, Method, shift_plane

    run = cell_run(8, ("box", 1, 2), 1)
    summary, planes, t0 = run["summary"], run["planes"], run["keyframe_tick"]
    nx, ny, nz = summary.layout.nx, summary.layout.ny, summary.layout.nz
    cells = nx * ny * nz
    z = zstandard.ZstdCompressor(level=1, write_content_size=True)

    def varints(values) -> bytes:
        out = bytearray()
        for v in values:
            while True:
                byte, v = v & 0x7F, v >> 7
                out.append(byte | (0x80 if v else 0))
                if not v:
                    break
        return bytes(out)

    def stream(raw_varints: bytes, count: int) -> bytes:
        frame = z.compress(raw_varints)
        return struct.pack("<II", count, len(frame)) + frame

    rule = StepRule.of(summary.cells, summary.effects, nz)
    set_cells = int(bitplanes.unpack(shift_plane(planes[t0], rule.shifts(t0).tolist(), nx), nx).sum())
    cases = [
        ("unknown_method", bytes([7]) + struct.pack("<I", 0), "method 7 is not defined", False),
        ("position_past_the_grid", bytes([Method.POSITIONS]) + stream(varints([cells]), 1),
         f"position {cells} lies outside the {cells} cells", False),
        ("varint_not_shortest", bytes([Method.POSITIONS]) + stream(b"\x80\x00", 1),
         "0 as a two-byte varint: the frame is longer than count x L (L = 1 on 120 cells)", False),
        ("trailing_bytes", bytes([Method.POSITIONS]) + stream(varints([3]), 1) + b"\x00", "bytes after the last stream", False),
        ("runs_past_the_grid", bytes([Method.RUNS]) + stream(varints([cells, 0]), 2), "runs cover more cells than the grid", False),
        ("xor_wrong_size", bytes([Method.XOR]) + z.compress(bytes(4 * bitplanes.words_per_row(nx) * ny * nz - 4)),
         "the xor plane's content size is not the plane's bytes", False),
        ("split_death_rank_past_the_set_cells", bytes([Method.SPLIT]) + stream(varints([set_cells]), 1) + struct.pack("<I", 0),
         f"death rank {set_cells} among the {set_cells} set cells of the viewer's shifted plane", True),
    ]
    out = []
    for name, step, why, state in cases:
        frame = messages.CellDelta(t0, t0 + 1, (step,), bytes(16), 1700000000050000)
        out.append({"name": name, "after": "cell_keyframe_8bit", "body": "cell_delta", "hex": messages.encode(frame).hex(), "reason": why,
                    "depends_on_the_viewers_plane": state})
    # a keyframe that carries a spread state the scene (spread 1) does not have: flags 1
    window_planes, window_shifts = run["window"]
    key = bytearray(CellCompressor(1).keyframe(window_planes, window_shifts, nx, run["spread_state"]))
    key[0] = 1
    keyframe = messages.CellKeyframe(t0, bytes(key), bytes(16), 1700000000000000)
    out.append({"name": "keyframe_flags_past_the_scenes_spread", "after": None, "body": "cell_keyframe", "hex": messages.encode(keyframe).hex(),
                "reason": "flags say a spread state follows, the scene's spread is 1", "depends_on_the_viewers_plane": False})
    return out


def cell_run(bits: int, smoothing: tuple[str, int, int], spread: int) -> dict:
    """A tiny deterministic cell stream (pure NumPy, the protocol's own rules): 8x3x5 cells, 5 tiles of 8x3, wind
    [0, 1, 0.5], the cld plane of each tick t a fixed pseudo-random pattern moved by the wind, smoothed as stated;
    the atlases are what a viewer must compute (its hash in each frame)."""
    import numpy as np

    from flatcloud.proto import bitplanes
    from flatcloud.proto import messages
    from flatcloud.proto.atlas import AtlasLayout
    from flatcloud.proto.cell_stream import StepRule, keyframe_window
    from flatcloud.proto.cells import shift_plane
    from flatcloud.proto.smoothing import SmoothingHistory

    layout = AtlasLayout(8, 3, 5, bits)
    kernel, radius, frames = smoothing
    cells = messages.CellSettings(radius, frames, kernel, spread, (0.0, 1.0, 0.5))
    summary = messages.SceneSummary(layout, 20.0, ("growth", "smoothing", "wind"), messages.Light((0.0, 0.6, 0.8), 0.9, 80.0), 7, "tiny", cells)
    rule = StepRule.of(cells, summary.effects, layout.nz)
    rng = np.random.default_rng(bits)
    planes = [bitplanes.pack(rng.random((5, 3, 8)) < 0.3)]
    for t in range(1, 12):
        flips = bitplanes.pack(rng.random((5, 3, 8)) < 0.1)
        planes.append(shift_plane(planes[-1], rule.shifts(t - 1).tolist(), layout.nx) ^ flips)
    history = SmoothingHistory(rule.smoothing, bitplanes.unpack(planes[0], 8), 0)
    atlases = {0: history.atlas(layout)}
    for t in range(1, 12):
        history.push(bitplanes.unpack(planes[t], 8), t)
        atlases[t] = history.atlas(layout)
    t0 = 7
    ticks, state = keyframe_window(rule, 0, t0)
    window = ([planes[t] for t in ticks], [rule.shifts(a - 1) if a != b else np.zeros(5, np.int32) for a, b in zip(ticks, ticks[1:])])
    return {"summary": summary, "planes": planes, "atlases": atlases, "keyframe_tick": t0, "window": window, "spread_state": state}


def vectors() -> dict:
    """The content of ``vectors/frames.json``: each message encoded by ``messages.encode``, with its fields."""
    from flatcloud.proto import flatcloud_pb2 as pb
    from flatcloud.proto import messages

    wire_messages, layout, base, new = vector_messages()
    frames = []
    for name, msg in wire_messages:
        data = messages.encode(msg)
        frame = pb.Frame.FromString(data)
        body = frame.WhichOneof("body")
        part = getattr(frame, body)
        frames.append({"name": name, "type": type(part).DESCRIPTOR.name, "body": body, "message": fields(part), "hex": data.hex()})
    layout_fields = {"nx": layout.nx, "ny": layout.ny, "nz": layout.nz, "bits": layout.bits, "cols": layout.cols, "rows": layout.rows}
    return {
        "description": "flatcloud wire protocol v1 test vectors: each frame's bytes (hex) and the message they carry, by the "
                       "schema's field and enum names (see README.md, Test vectors). The atlas for keyframe/delta is 4x2x3, "
                       "8-bit (cols 3, rows 1); base all zeros, new has tile 1 = [[1,2,3,4],[5,6,7,255]]. The cell_* vectors "
                       "are a tiny 8x3x5 cell stream (generate.py cell_run; 'cells' below: each tick's cld plane and atlas).",
        "atlas": {"layout": layout_fields, "base_hex": base.tobytes().hex(), "new_hex": new.tobytes().hex()},
        "frames": frames,
        "cells": {f"{bits}bit": cell_fields(bits, smoothing, spread) for bits, smoothing, spread in ((8, ("box", 1, 2), 1), (16, ("gaussian", 1, 2), 2))},
        "refused": refused_cell_frames(),
    }


def cell_fields(bits, smoothing, spread) -> dict:
    """Each tick's packed cld plane and raw atlas (hex) of :func:`cell_run`: what a viewer's replica must hold."""
    run = cell_run(bits, smoothing, spread)
    return {"planes_hex": [p.astype("<u4").tobytes().hex() for p in run["planes"]],
            "atlases_hex": [run["atlases"][t].tobytes().hex() for t in sorted(run["atlases"])]}


def write_vectors(path: Path = VECTORS) -> Path:
    path.write_text(json.dumps(vectors(), indent=1) + "\n")
    return path


if __name__ == "__main__":
    print(write_vectors() if sys.argv[1:] == ["vectors"] else generate(HERE))
    sys.exit(0)
