"""Wire codec: the shipped test vectors both ways, and refusal of every kind of bad frame."""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest
import zstandard

from flatcloud.proto import flatcloud_pb2 as pb
from flatcloud.proto import generate as gen
from flatcloud.proto import limits
from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout

VECTORS = json.loads(resources.files("flatcloud.proto").joinpath("vectors/frames.json").read_text())


@pytest.mark.parametrize("vector", VECTORS["frames"], ids=lambda v: v["name"])
def test_vectors_both_ways_by_the_schema_alone(vector):
    """Fields (schema names) -> bytes and bytes -> fields, with nothing but flatcloud.proto's descriptors."""
    frame = pb.Frame()
    getattr(frame, vector["body"]).CopyFrom(gen.from_fields(getattr(pb, vector["type"]), vector["message"]))
    assert frame.SerializeToString(deterministic=True).hex() == vector["hex"]
    parsed = pb.Frame.FromString(bytes.fromhex(vector["hex"]))
    assert parsed.WhichOneof("body") == vector["body"]
    assert gen.fields(getattr(parsed, vector["body"])) == vector["message"]


@pytest.mark.parametrize("vector", VECTORS["frames"], ids=lambda v: v["name"])
def test_vectors_both_ways(vector):
    """The codec: the vector's bytes decode to the message generate.py encoded, and encode back to the same bytes."""
    msg = dict(gen.vector_messages()[0])[vector["name"]]
    assert messages.encode(msg).hex() == vector["hex"]
    assert messages.decode(bytes.fromhex(vector["hex"])) == msg


def test_vectors_file_is_what_generate_writes():
    assert gen.vectors() == VECTORS, "run: python proto/generate.py vectors"


def test_vector_names_are_the_schemas():
    """Every field a vector names is the schema's (an unknown name would raise KeyError in from_fields), enums by name."""
    def names(cls, values):
        for name, v in values.items():
            fd = cls.DESCRIPTOR.fields_by_name[name]
            if fd.message_type is not None:
                names(getattr(pb, fd.message_type.name), v)
            if fd.enum_type is not None:
                assert all(x in fd.enum_type.values_by_name for x in (v if fd.is_repeated else [v])), (name, v)
    for vector in VECTORS["frames"]:
        names(getattr(pb, vector["type"]), vector["message"])
        assert pb.Frame.DESCRIPTOR.fields_by_name[vector["body"]].message_type.name == vector["type"]
    assert set(VECTORS["atlas"]["layout"]) == set(pb.AtlasLayout.DESCRIPTOR.fields_by_name)


def test_vectors_cover_every_message_type():
    assert {v["type"] for v in VECTORS["frames"]} == {"Hello", "Welcome", "Keyframe", "Delta", "Error", "Ping", "Pong",
                                                       "KeyframeRequest", "SceneUpdate", "WeatherChange", "ChangeResult",
                                                       "CellKeyframe", "CellDelta", "ReplayControl"}


V1_VECTORS = json.loads(resources.files("flatcloud.proto").joinpath("vectors/frames_v1.json").read_text())


@pytest.mark.parametrize("vector", V1_VECTORS["frames"], ids=lambda v: v["name"])
def test_protocol_v1_vectors_keep_their_bytes(vector):
    """The vectors as protocol v1 shipped them (frozen, never regenerated): the same messages still encode to the
    same bytes, and the schema reads every field added since as its default (what a v1 peer neither sends nor reads)."""
    msg = dict(gen.vector_messages()[0])[vector["name"]]
    assert messages.encode(msg).hex() == vector["hex"]
    parsed = gen.fields(getattr(pb.Frame.FromString(bytes.fromhex(vector["hex"])), vector["body"]))
    assert {k: parsed[k] for k in vector["message"]} == vector["message"]
    assert parsed.get("codecs", []) == [] and parsed.get("codec", "CODEC_UNSPECIFIED") == "CODEC_UNSPECIFIED"


def test_cell_vectors_rebuild_the_documented_atlases():
    """Welcome, CellKeyframe, CellDelta and a two-step CellDelta of each grid, applied by a viewer's replica, give
    the planes and atlases the vectors file lists (8-bit box, 16-bit gaussian with spread 2)."""
    from flatcloud.client.cell_replica import CellReplica

    frames = {v["name"]: messages.decode(bytes.fromhex(v["hex"])) for v in VECTORS["frames"]}
    for name, run in VECTORS["cells"].items():
        welcome = frames[f"welcome_cells_{name}"]
        layout = welcome.scene.layout
        assert welcome.codec is messages.Codec.CELLS and layout.bits == int(name.removesuffix("bit"))
        atlases = [np.frombuffer(bytes.fromhex(h), layout.dtype).reshape(layout.shape) for h in run["atlases_hex"]]
        planes = [bytes.fromhex(h) for h in run["planes_hex"]]
        rep = CellReplica(layout, welcome.scene)
        for key in (f"cell_keyframe_{name}", f"cell_delta_{name}", f"cell_delta_{name}_two_steps"):
            applied = rep.apply(frames[key])
            assert applied.hash_ok and rep.valid
            assert np.array_equal(rep.atlas, atlases[rep.tick]), key
            assert rep.plane.astype("<u4").tobytes() == planes[rep.tick]
        assert rep.tick == 10 and layout.nz > layout.cols        # several tiles, several rows of them
    update = frames["scene_update_cells"]
    assert update.scene.cells.wind == (1.0, -0.5) and update.tick == 12


CELL_BAD = [
    (messages.encode(messages.CellDelta(5, 5, (), b"h" * 16)), "does not go forward"),
    (messages.encode(messages.CellDelta(1, 3, (b"\x01",), b"h" * 16)), "carries 1 steps, it needs 2"),
    (messages.encode(messages.CellDelta(1, 2 + messages.MAX_CELL_STEPS, (b"",) * (1 + messages.MAX_CELL_STEPS), b"h" * 16)), "spans 65 ticks"),
    (messages.encode(messages.CellDelta(1, 2, (b"",), b"short")), "atlas hash must be 16 bytes"),
    (messages.encode(messages.CellKeyframe(1, b"", b"")), "atlas hash must be 16 bytes"),
    (messages.encode(messages.Hello(1, "", "", (messages.Codec.CELLS,) * 9)), "lists 9 codecs"),
]


@pytest.mark.parametrize("data, what", CELL_BAD, ids=[b[1] for b in CELL_BAD])
def test_bad_cell_frames_are_refused_with_a_reason(data, what):
    with pytest.raises(messages.ProtocolError) as info:
        messages.decode(data)
    assert what in info.value.message and info.value.code is messages.ErrorCode.BAD_FRAME


def test_cell_settings_are_checked_against_the_scene_limits():
    layout = AtlasLayout(8, 3, 5)

    def welcome(cells, codec=messages.Codec.CELLS):
        return messages.encode(messages.Welcome(messages.SceneSummary(layout, 20.0, cells=cells), codec=codec))

    assert messages.decode(welcome(messages.CellSettings(8, 16, "box", 16, (8.0, -8.0)))).scene.cells.radius == 8
    for bad, what in [(messages.CellSettings(9, 2), "outside the scene limits"), (messages.CellSettings(1, 0), "outside the scene limits"),
                      (messages.CellSettings(1, 2, "box", 17), "outside the scene limits"),
                      (messages.CellSettings(8, 16, "gaussian", 1), "32-bit limit"), (messages.CellSettings(wind=()), "wind of 0 speeds"),
                      (messages.CellSettings(wind=(9.0,)), "at most 8 cells"), (messages.CellSettings(wind=(float("nan"),)), "finite"),
                      (messages.CellSettings(wind=(0.0,) * 6), "wind of 6 speeds")]:
        with pytest.raises(messages.ProtocolError, match=what):
            messages.decode(welcome(bad))
    with pytest.raises(messages.ProtocolError, match="exactly when"):
        messages.decode(welcome(None))
    with pytest.raises(messages.ProtocolError, match="exactly when"):
        messages.decode(welcome(messages.CellSettings(), messages.Codec.ATLAS))
    frame = pb.Frame.FromString(welcome(messages.CellSettings()))
    frame.welcome.scene.cells.kernel = 9
    with pytest.raises(messages.ProtocolError, match="unknown smoothing kernel"):
        messages.decode(frame.SerializeToString())


def test_unknown_codecs_in_a_hello_are_ignored():
    f = pb.Frame()
    f.hello.protocol_version = 1
    f.hello.codecs.extend([7, pb.CODEC_CELLS, 0])
    assert messages.decode(f.SerializeToString()).codecs == (messages.Codec.CELLS,)


def test_hello_vector_decoded_by_hand():
    # 0a 14: field 1 (hello), 20 bytes; 08 01: version 1; 12 06 "secret"; 1a 08 "viewer-a"
    assert bytes.fromhex(VECTORS["frames"][0]["hex"]) == b"\x0a\x14\x08\x01\x12\x06secret\x1a\x08viewer-a"


BAD = [
    (b"", "empty frame"),
    (b"\xff\xff\xff", "not a flatcloud frame"),
    (b"\x0a\x05\x08", "not a flatcloud frame"),                                         # truncated
    (messages.encode(messages.Hello(1, "x" * (limits.MAX_TOKEN_BYTES + 1))), "token"),
    (messages.encode(messages.Hello(1, "", "n" * 65)), "viewer name"),
    (messages.encode(messages.Delta(5, 5, (), b"", b"h" * 16)), "does not go forward"),
    (messages.encode(messages.Delta(1, 2, (3, 2), b"", b"h" * 16)), "strictly increasing"),
    (messages.encode(messages.Delta(1, 2, (2, 2), b"", b"h" * 16)), "strictly increasing"),
    (messages.encode(messages.Delta(1, 2, (), b"", b"short")), "atlas hash must be 16 bytes"),
    (messages.encode(messages.Keyframe(1, b"", b"")), "atlas hash must be 16 bytes"),
    (b"\x72\x02\x18\x09", "not pause, resume or seek"),                               # replay_control, action 9
    (b"\x72\x00", "not pause, resume or seek"),                                       # replay_control, no action
]


@pytest.mark.parametrize("data, what", BAD, ids=[b[1] for b in BAD])
def test_bad_frames_are_refused_with_a_reason(data, what):
    with pytest.raises(messages.ProtocolError) as info:
        messages.decode(data)
    assert what in info.value.message and info.value.code is messages.ErrorCode.BAD_FRAME


def test_layout_fields_are_checked():
    from flatcloud.proto import flatcloud_pb2 as pb

    def welcome(**layout):
        f = pb.Frame()
        f.welcome.scene.atlas.CopyFrom(pb.AtlasLayout(**layout))
        f.welcome.scene.tick_hz = 20
        return f.SerializeToString()

    messages.decode(welcome(nx=4, ny=2, nz=3, bits=8, cols=3, rows=1))
    for bad, what in [(dict(nx=4, ny=2, nz=3, bits=12, cols=3, rows=1), "8 or 16"),
                      (dict(nx=4, ny=2, nz=3, bits=8, cols=2, rows=2), "does not match"),
                      (dict(nx=0, ny=2, nz=3, bits=8, cols=3, rows=1), "empty or over"),
                      (dict(nx=4096, ny=4096, nz=4096, bits=8, cols=64, rows=64), "empty or over")]:
        with pytest.raises(messages.ProtocolError, match=what):
            messages.decode(welcome(**bad))


def test_oversize_frame_is_refused_before_parsing():
    with pytest.raises(messages.ProtocolError) as info:
        messages.decode(b"\x00" * 5000, max_size=4096)
    assert info.value.code is messages.ErrorCode.TOO_LARGE


def test_unknown_error_code_and_future_fields_are_tolerated():
    from flatcloud.proto import flatcloud_pb2 as pb

    f = pb.Frame()
    f.error.code = 77
    f.error.message = "from the future"
    assert messages.decode(f.SerializeToString()) == messages.Error(messages.ErrorCode.UNSPECIFIED, "from the future")
    # an unknown field number inside Ping (a newer minor revision) is skipped
    data = messages.encode(messages.Ping(5, 6))
    extended = data[:1] + bytes([data[1] + 2]) + data[2:] + b"\x78\x01"   # field 15 varint 1 inside ping
    assert messages.decode(extended) == messages.Ping(5, 6)


def test_random_and_mutated_frames_never_raise_anything_else():
    rng = np.random.default_rng(1234)
    seeds = [bytes.fromhex(v["hex"]) for v in VECTORS["frames"]]
    results = {"ok": 0, "refused": 0}
    for n in range(6000):
        if n % 3 == 0:
            data = rng.bytes(int(rng.integers(0, 200)))
        else:
            data = bytearray(seeds[n % len(seeds)])
            if n % 3 == 1 and data:
                for _ in range(int(rng.integers(1, 4))):
                    data[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))
            else:
                data = data[: int(rng.integers(0, len(data) + 1))]
        try:
            messages.decode(bytes(data))
            results["ok"] += 1
        except messages.ProtocolError:
            results["refused"] += 1
    assert results["refused"] > 1000 and results["ok"] > 100


def test_schema_file_and_generated_module_agree(tmp_path):
    """The committed flatcloud_pb2.py is what protoc makes of flatcloud.proto today."""
    import importlib.util
    import sys
    from pathlib import Path

    here = Path(messages.__file__).parent
    spec = importlib.util.spec_from_file_location("generate", here / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    fresh = gen.generate(tmp_path)
    assert fresh.read_text() == (here / "flatcloud_pb2.py").read_text(), "run: python proto/generate.py"
    assert "generate" not in sys.modules


def test_zstd_bomb_header_is_refused_before_allocation():
    from flatcloud.proto.delta import decode_keyframe

    layout = AtlasLayout(64, 64, 32)
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\x00" * (256 << 20))   # 256 MiB of zeros in a few KB
    assert len(bomb) < 20000
    with pytest.raises(messages.ProtocolError, match="declares 268435456 bytes"):
        decode_keyframe(bomb, layout)
    # without a content size in the header
    no_size = zstandard.ZstdCompressor(write_content_size=False).compress(b"\x00" * 1000)
    with pytest.raises(messages.ProtocolError, match="does not state its content size"):
        decode_keyframe(no_size, layout)


def test_delta_and_keyframe_vectors_rebuild_the_documented_atlas():
    from flatcloud.proto.delta import apply_delta, atlas_hash, decode_keyframe

    a = VECTORS["atlas"]
    layout = AtlasLayout(*(a["layout"][k] for k in ("nx", "ny", "nz", "bits")))
    assert (layout.cols, layout.rows) == (a["layout"]["cols"], a["layout"]["rows"])
    base = np.frombuffer(bytes.fromhex(a["base_hex"]), np.uint8).reshape(layout.shape).copy()
    new = np.frombuffer(bytes.fromhex(a["new_hex"]), np.uint8).reshape(layout.shape)
    frames = {v["name"]: messages.decode(bytes.fromhex(v["hex"])) for v in VECTORS["frames"]}
    apply_delta(base, layout, frames["delta"].tiles, frames["delta"].diffs)
    assert np.array_equal(base, new) and atlas_hash(base) == frames["delta"].atlas_hash
    assert np.array_equal(decode_keyframe(frames["keyframe"].atlas, layout), new)
    assert new[0:2, 4:8].tolist() == [[1, 2, 3, 4], [5, 6, 7, 255]]


def test_limits_just_over_are_refused():
    from flatcloud.server.sim.scene import SceneError, parse_scene

    ok_change = messages.encode(messages.WeatherChange("t", 1, "x" * limits.MAX_CHANGE_BYTES))
    assert messages.decode(ok_change).change == "x" * limits.MAX_CHANGE_BYTES
    with pytest.raises(messages.ProtocolError, match="change is longer"):
        messages.decode(messages.encode(messages.WeatherChange("t", 1, "x" * (limits.MAX_CHANGE_BYTES + 1))))
    assert messages.decode(messages.encode(messages.Hello(1, "t" * limits.MAX_TOKEN_BYTES))).token == "t" * limits.MAX_TOKEN_BYTES
    many = "\n".join("[[ellipsoids]]\ncenter = [1, 1, 1]\nradii = [1, 1, 1]" for _ in range(limits.MAX_ELLIPSOIDS + 1))
    with pytest.raises(SceneError, match="over the limit of 256"):
        parse_scene("[grid]\nsize = [4, 4, 4]\n" + many)
    parse_scene("[grid]\nsize = [4, 4, 4]\n" + "\n".join(many.split("\n")[3:]))     # exactly 256 is fine


@pytest.mark.parametrize("bits", [8, 16])
def test_worst_case_frames_fit_the_max_frame_formula(bits):
    """Incompressible keyframes and deltas listing every tile (the tile list itself takes ~2 bytes a tile) fit."""
    from flatcloud.client.session import max_frame_for
    from flatcloud.proto.delta import Compressor, atlas_bytes, atlas_hash

    layout = AtlasLayout(2, 2, limits.MAX_GRID_SIDE, bits)
    rng = np.random.default_rng(5)
    dtype = np.uint8 if bits == 8 else np.uint16
    base = np.zeros(layout.shape, dtype)
    new = rng.integers(0, np.iinfo(dtype).max, layout.shape, dtype=dtype, endpoint=True)
    z = Compressor(1)
    tiles, diffs = z.delta(base, new, layout)
    assert len(tiles) == layout.nz
    h = atlas_hash(new)
    frames = [messages.encode(messages.Keyframe(2**63, z.keyframe(new), h, 2**63)), messages.encode(messages.Delta(2**62, 2**63, tiles, diffs, h, 2**63))]
    bound = limits.max_frame_bytes(atlas_bytes(layout))
    assert max_frame_for(layout) == bound and max(map(len, frames)) <= bound
    assert limits.MAX_FRAME_BYTES == limits.max_frame_bytes(limits.MAX_ATLAS_BYTES)


def test_zstd_level_range_is_checked_in_one_place():
    from flatcloud.proto.delta import Compressor

    for level in (limits.MIN_ZSTD_LEVEL, limits.MAX_ZSTD_LEVEL):
        assert Compressor(level).level == level
    for level in (limits.MIN_ZSTD_LEVEL - 1, limits.MAX_ZSTD_LEVEL + 1):
        with pytest.raises(ValueError, match=f"zstd level must be in {limits.MIN_ZSTD_LEVEL}..{limits.MAX_ZSTD_LEVEL}"):
            Compressor(level)


def test_the_weather_light_and_every_viewer_default_are_one_light():
    """The server's Welcome light, LightSettings() and the render/view flags' defaults come from one place."""
    import argparse

    from flatcloud.client.lighting import LightSettings
    from flatcloud.commands.render import add_light_arguments, settings_from

    wire, viewer = messages.Light(), LightSettings()
    assert np.allclose(wire.direction, viewer.direction, rtol=0, atol=1e-7) and abs(np.linalg.norm(wire.direction) - 1) < 1e-7
    assert (wire.albedo, wire.extinction) == (np.float32(viewer.albedo), np.float32(viewer.extinction))
    assert messages.decode(messages.encode(messages.Welcome(messages.SceneSummary(AtlasLayout(4, 2, 3), 1.0)))).scene.light == wire
    p = argparse.ArgumentParser()
    add_light_arguments(p)
    assert settings_from(p.parse_args([])) == viewer


def test_every_cell_delta_method_of_the_vectors_gives_the_documented_atlas():
    """cell_delta_{8,16}bit_{xor,positions,runs,split}: the same step in each payload method, each exact."""
    from flatcloud.client.cell_replica import CellReplica
    from flatcloud.proto.cells import Method

    frames = {v["name"]: messages.decode(bytes.fromhex(v["hex"])) for v in VECTORS["frames"]}
    for name, run in VECTORS["cells"].items():
        welcome = frames[f"welcome_cells_{name}"]
        layout = welcome.scene.layout
        want = np.frombuffer(bytes.fromhex(run["atlases_hex"][8]), layout.dtype).reshape(layout.shape)
        for method in Method:
            frame = frames[f"cell_delta_{name}_{method.name.lower()}"]
            assert frame.steps[0][0] == method
            rep = CellReplica(layout, welcome.scene)
            assert rep.apply(frames[f"cell_keyframe_{name}"]).hash_ok
            assert rep.apply(frame).hash_ok and np.array_equal(rep.atlas, want), (name, method)
            assert rep.plane.astype("<u4").tobytes().hex() == run["planes_hex"][8]


def test_every_refused_cell_vector_is_refused_and_the_last_good_atlas_stays():
    from flatcloud.client.cell_replica import CellReplica

    frames = {v["name"]: messages.decode(bytes.fromhex(v["hex"])) for v in VECTORS["frames"]}
    welcome = frames["welcome_cells_8bit"]
    assert {r["name"] for r in VECTORS["refused"]} >= {"unknown_method", "split_death_rank_past_the_set_cells",
                                                       "keyframe_flags_past_the_scenes_spread"}
    for case in VECTORS["refused"]:
        rep = CellReplica(welcome.scene.layout, welcome.scene)
        if case["after"]:
            assert rep.apply(frames[case["after"]]).hash_ok
        good, tick = rep.atlas.copy(), rep.tick
        frame = messages.decode(bytes.fromhex(case["hex"]))         # the message decodes: only the payload is refused
        assert type(frame).__name__ == {"cell_delta": "CellDelta", "cell_keyframe": "CellKeyframe"}[case["body"]]
        with pytest.raises(messages.ProtocolError):
            rep.apply(frame)
        assert not rep.valid and rep.tick == tick and np.array_equal(rep.atlas, good), case["name"]


def test_a_restart_inside_a_two_step_delta_and_a_scene_without_smoothing():
    """cell_delta_8bit_restart_inside: a SceneUpdate at 9 changes the kernel, one CellDelta carries 8 -> 10, the viewer
    restarts at 8 between the steps; *_no_smoothing: flags 0, one plane, the atlas cld x max, whatever the spread."""
    from flatcloud.client.cell_replica import CellReplica

    frames = {v["name"]: messages.decode(bytes.fromhex(v["hex"])) for v in VECTORS["frames"]}
    welcome = frames["welcome_cells_8bit"]
    rep = CellReplica(welcome.scene.layout, welcome.scene)
    for name in ("cell_keyframe_8bit", "cell_delta_8bit"):
        assert rep.apply(frames[name]).hash_ok
    update = frames["scene_update_cells_restart"]
    assert update.tick == 9 and update.scene.cells.kernel == "gaussian"
    rep.scene_update(update.tick, update.scene)
    delta = frames["cell_delta_8bit_restart_inside"]
    assert (delta.base_tick, delta.tick, len(delta.steps)) == (8, 10, 2)
    assert rep.apply(delta).hash_ok and rep.tick == 10
    # without the restart (the update left out) the same steps give another atlas: the vector can fail
    plain = CellReplica(welcome.scene.layout, welcome.scene)
    for name in ("cell_keyframe_8bit", "cell_delta_8bit"):
        plain.apply(frames[name])
    assert not plain.apply(delta).hash_ok

    off = frames["welcome_cells_no_smoothing"]
    assert "smoothing" not in off.scene.effects and off.scene.cells.spread == 2
    key = frames["cell_keyframe_no_smoothing"]
    assert key.payload[0] == 0 and int.from_bytes(key.payload[1:3], "little") == 1       # flags 0, one plane
    rep = CellReplica(off.scene.layout, off.scene)
    for name in ("cell_keyframe_no_smoothing", "cell_delta_no_smoothing"):
        assert rep.apply(frames[name]).hash_ok
    assert set(np.unique(rep.atlas)) <= {0, 255}
