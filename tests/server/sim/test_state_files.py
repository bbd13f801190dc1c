"""State files are untrusted input: every size is checked from the zip and .npy headers before
anything is decompressed, and each refusal is a StateError naming the file, the member and the problem."""

from __future__ import annotations

import io
import struct
import tracemalloc
import zipfile

import numpy as np
import pytest

from helpers import make_scene
from flatcloud.commands import main
from flatcloud.server.sim.state import MAX_TICK, CloudState, StateError, load_state, load_state_atlas, save_state

SCENE = make_scene((33, 17, 6))
SHAPE = SCENE.shape


def good_arrays(**override):
    arrays = dict(hum=np.zeros(SHAPE, np.uint8), act=np.zeros(SHAPE, np.uint8), cld=np.ones(SHAPE, np.uint8),
                  density=np.zeros(SHAPE, np.float32), atlas=np.zeros(SCENE.layout.shape, np.uint8),
                  tick=np.int64(5), seed=np.uint64(7))
    arrays.update(override)
    return {k: v for k, v in arrays.items() if v is not None}


def npy_bytes(shape, dtype, data: bytes = b"") -> bytes:
    """An .npy header declaring ``shape`` of ``dtype``, followed by ``data`` (however short)."""
    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(f, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": tuple(shape)})
    return f.getvalue() + data


def write_zip(path, members: dict[str, bytes], compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression) as z:
        for name, data in members.items():
            z.writestr(name + ".npy", data)


def test_a_good_state_file_reads_back(tmp_path):
    state = CloudState(np.ones(SHAPE, bool), np.zeros(SHAPE, bool), np.asfortranarray(np.eye(17, 33, dtype=bool)[None].repeat(6, 0)), tick=12)
    save_state(tmp_path / "s.npz", state, np.zeros(SHAPE, np.float32), np.zeros(SCENE.layout.shape, np.uint8), 7)
    back = load_state(tmp_path / "s.npz", SCENE)
    assert back.equals(state)
    layout, atlas, tick = load_state_atlas(tmp_path / "s.npz")
    assert layout == SCENE.layout and atlas.shape == SCENE.layout.shape and tick == 12


def test_fortran_order_members_read_the_same(tmp_path):
    cld = np.asfortranarray(np.random.default_rng(1).integers(0, 2, SHAPE, np.uint8))
    np.savez(tmp_path / "f.npz", **good_arrays(cld=cld))
    assert np.array_equal(load_state(tmp_path / "f.npz", SCENE).cld, cld.astype(bool))


def test_zip_bomb_is_refused_from_its_headers_without_decompressing(tmp_path):
    bomb = tmp_path / "bomb.npz"
    declared = 256 << 20                                  # 256 MiB of zeros, a few hundred KiB on disk
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("hum.npy", "w", force_zip64=True) as f:
            f.write(npy_bytes((declared,), np.uint8))
            chunk = bytes(16 << 20)
            for _ in range(declared // len(chunk)):
                f.write(chunk)
        for name in ("act", "cld"):
            z.writestr(name + ".npy", npy_bytes(SHAPE, np.uint8, bytes(SCENE.cells)))
        z.writestr("tick.npy", npy_bytes((), np.int64, struct.pack("<q", 0)))
    assert bomb.stat().st_size < 2 << 20
    tracemalloc.start()
    try:
        with pytest.raises(StateError) as info:
            load_state(bomb, SCENE)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(bomb) in str(info.value) and "hum" in str(info.value) and "256.0 MiB" in str(info.value)
    assert peak < 4 << 20, f"refusing the bomb allocated {peak} bytes"


def test_a_header_claiming_9_tib_is_refused_from_the_header(tmp_path):
    path = tmp_path / "huge.npz"
    write_zip(path, {"hum": npy_bytes((1 << 23, 1 << 10, 1 << 10), np.uint8, bytes(100)),
                     "act": npy_bytes(SHAPE, np.uint8, bytes(SCENE.cells)), "cld": npy_bytes(SHAPE, np.uint8, bytes(SCENE.cells)),
                     "tick": npy_bytes((), np.int64, bytes(8))})
    with pytest.raises(StateError, match=r"hum: header declares shape .*8\.0 TiB.*truncated"):
        load_state(path, SCENE)
    with pytest.raises(StateError, match="cld: header declares shape"):
        write_zip(path, {"cld": npy_bytes((9 << 40,), np.uint8), "atlas": npy_bytes((3, 3), np.uint8, bytes(9))})
        load_state_atlas(path)


def test_a_plain_npy_is_refused_clearly(tmp_path):
    path = tmp_path / "cld.npy"
    np.save(path, np.zeros(SHAPE, np.uint8))
    with pytest.raises(StateError, match=r"cld\.npy: this is a plain \.npy array; a state file is an \.npz with hum, act, cld"):
        load_state(path, SCENE)
    with pytest.raises(StateError, match="plain .npy"):
        load_state_atlas(path)


@pytest.mark.parametrize("tick, problem", [(np.int64(2**63 - 1), "outside 0.."), (np.int64(-1), "outside 0.."),
                                           (np.uint64(MAX_TICK), "outside 0.."), (np.float64(3.0), "dtype <f8"),
                                           (np.array([1, 2]), "expected a scalar")])
def test_ticks_out_of_range_or_of_the_wrong_type_are_refused(tmp_path, tick, problem):
    np.savez(tmp_path / "t.npz", **good_arrays(tick=tick))
    with pytest.raises(StateError, match=f"t.npz: tick: .*{problem}"):
        load_state(tmp_path / "t.npz", SCENE)


@pytest.mark.parametrize("member, value, problem", [
    ("cld", np.zeros(SHAPE, np.float32), "dtype <f4"),
    ("hum", np.zeros(SHAPE, ">u2"), "dtype >u2"),
    ("act", np.zeros((6, 17), np.uint8), "shape"),
    ("hum", np.array([None] * 3, dtype=object), "Python objects"),
    ("cld", np.full(SHAPE, 3, np.uint8), "only 0 and 1"),
])
def test_wrong_members_are_refused_naming_the_member(tmp_path, member, value, problem):
    np.savez(tmp_path / "m.npz", **good_arrays(**{member: value}))
    with pytest.raises(StateError, match=f"m.npz: {member}: .*{problem}"):
        load_state(tmp_path / "m.npz", SCENE)


def test_a_missing_member_is_named(tmp_path):
    np.savez(tmp_path / "m.npz", **good_arrays(act=None))
    with pytest.raises(StateError, match="m.npz: act: missing"):
        load_state(tmp_path / "m.npz", SCENE)


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.99])
def test_a_truncated_file_is_refused(tmp_path, cut):
    save_state(tmp_path / "s.npz", CloudState.empty(SHAPE), np.zeros(SHAPE, np.float32), np.zeros(SCENE.layout.shape, np.uint8), 7)
    data = (tmp_path / "s.npz").read_bytes()
    (tmp_path / "s.npz").write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(StateError, match="s.npz"):
        load_state(tmp_path / "s.npz", SCENE)
    with pytest.raises(StateError, match="s.npz"):
        load_state_atlas(tmp_path / "s.npz")


def test_a_member_with_a_corrupted_byte_fails_its_crc(tmp_path):
    np.savez(tmp_path / "c.npz", **good_arrays())
    data = bytearray((tmp_path / "c.npz").read_bytes())
    at = data.index(b"cld.npy") + 7 + 200                # inside cld's data (stored, not compressed)
    data[at] ^= 0x01
    (tmp_path / "c.npz").write_bytes(bytes(data))
    with pytest.raises(StateError, match=r"c.npz: cld: unreadable .*CRC"):
        load_state(tmp_path / "c.npz", SCENE)


def test_a_member_padded_past_its_header_is_refused(tmp_path):
    write_zip(tmp_path / "p.npz", {"hum": npy_bytes(SHAPE, np.uint8, bytes(SCENE.cells + 5))})
    with pytest.raises(StateError, match="hum: .*truncated or padded"):
        load_state(tmp_path / "p.npz", SCENE)


@pytest.mark.parametrize("volume", [np.zeros(7, np.float32), np.zeros((0, 4, 4), np.float32)], ids=["1-D", "zero-size"])
def test_render_state_input_refuses_bad_volumes(tmp_path, volume):
    np.savez(tmp_path / "r.npz", **good_arrays(density=volume))
    with pytest.raises(StateError, match="r.npz: density: "):
        load_state_atlas(tmp_path / "r.npz")


def test_render_state_input_refuses_an_atlas_of_the_wrong_shape(tmp_path):
    np.savez(tmp_path / "r.npz", **good_arrays(atlas=np.zeros((4, 4), np.uint8)))
    with pytest.raises(StateError, match="r.npz: atlas: has shape"):
        load_state_atlas(tmp_path / "r.npz")


@pytest.mark.parametrize("make", ["npy", "huge_tick", "bomb_header"])
def test_cli_init_refuses_bad_state_files_with_exit_2(tmp_path, capsys, make):
    path = tmp_path / ("s.npy" if make == "npy" else "s.npz")
    scene = tmp_path / "scene.toml"
    scene.write_text("[grid]\nsize = [33, 17, 6]\n")
    if make == "npy":
        np.save(path, np.zeros(SHAPE, np.uint8))
    elif make == "huge_tick":
        np.savez(path, **good_arrays(tick=np.int64(2**63 - 1)))
    else:
        write_zip(path, {"hum": npy_bytes((9 << 40,), np.uint8)})
    assert main(["sim", str(scene), "--init", str(path), "--ticks", "1"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "Traceback" not in err
