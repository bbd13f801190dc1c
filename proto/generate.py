"""Regenerate ``flatcloud_pb2.py`` from ``flatcloud.proto`` (needs the ``dev`` extra: grpcio-tools),
and the test vectors ``vectors/frames.json`` from the messages below.

    python proto/generate.py            # flatcloud_pb2.py
    python proto/generate.py vectors    # vectors/frames.json

Both outputs are committed so that installing flatcloud needs no protobuf
compiler; ``tests/test_proto_messages.py`` fails when either is stale.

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

    from flatcloud.proto import messages as m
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
    messages = [
        ("hello", m.Hello(1, "secret", "viewer-a")),
        ("hello_no_token", m.Hello(1, "", "")),
        ("welcome", m.Welcome(m.SceneSummary(tick_hz=20.0, effects=("growth", "wind"), light=m.Light((0.0, 0.6, 0.8), 0.9, 80.0), **tiny),
                              42, "flatcloud 0.1.0", 1)),
        ("keyframe", m.Keyframe(3, z.keyframe(new), h, 1700000000000000)),
        ("delta", m.Delta(2, 3, tiles, diffs, h, 1700000000050000)),
        ("delta_empty", m.Delta(3, 4, (), z.delta(new, new, layout)[1], h, 0)),
        ("error", m.Error(m.ErrorCode.UNAUTHORIZED, "wrong or missing token")),
        ("ping", m.Ping(99, 1700000000000000)),
        ("pong", m.Pong(99, 1700000000000000)),
        ("keyframe_request", m.KeyframeRequest("hash mismatch")),
        ("scene_update", m.SceneUpdate(10, m.SceneSummary(tick_hz=10.0, effects=("smoothing",), light=m.Light((0.0, 0.0, 1.0), 0.9, 80.0), **tiny))),
        ("weather_change", m.WeatherChange("admin-secret", 7, '{"wind": [0, 1, 2]}')),
        ("change_result", m.ChangeResult(7, True, "", -1, 120)),
    ]
    return messages, layout, base, new


def vectors() -> dict:
    """The content of ``vectors/frames.json``: each message encoded by ``messages.encode``, with its fields."""
    from flatcloud.proto import flatcloud_pb2 as pb
    from flatcloud.proto import messages as m

    messages, layout, base, new = vector_messages()
    frames = []
    for name, msg in messages:
        data = m.encode(msg)
        frame = pb.Frame.FromString(data)
        body = frame.WhichOneof("body")
        part = getattr(frame, body)
        frames.append({"name": name, "type": type(part).DESCRIPTOR.name, "body": body, "message": fields(part), "hex": data.hex()})
    layout_fields = {"nx": layout.nx, "ny": layout.ny, "nz": layout.nz, "bits": layout.bits, "cols": layout.cols, "rows": layout.rows}
    return {
        "description": "flatcloud wire protocol v1 test vectors: each frame's bytes (hex) and the message they carry, by the "
                       "schema's field and enum names (see README.md, Test vectors). The atlas for keyframe/delta is 4x2x3, "
                       "8-bit (cols 3, rows 1); base all zeros, new has tile 1 = [[1,2,3,4],[5,6,7,255]].",
        "atlas": {"layout": layout_fields, "base_hex": base.tobytes().hex(), "new_hex": new.tobytes().hex()},
        "frames": frames,
    }


def write_vectors(path: Path = VECTORS) -> Path:
    path.write_text(json.dumps(vectors(), indent=1) + "\n")
    return path


if __name__ == "__main__":
    print(write_vectors() if sys.argv[1:] == ["vectors"] else generate(HERE))
    sys.exit(0)
