"""Cell keyframes and cell deltas (proto/cells.py): exact round trips, and refusal of bad payloads."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import zstandard

from flatcloud.proto import bitplanes, cells, varint_streams
from flatcloud.proto.cells import CellCodecError, CellCompressor, Method, SpreadState
from flatcloud.proto.messages import ErrorCode, ProtocolError
from flatcloud.server.sim.twin import ReferenceSimulation, wind
from flatcloud.server.sim.scene import default_scene

SHAPES = [(5, 19, 37), (1, 1, 1), (3, 4, 32), (2, 3, 33), (4, 8, 64)]   # (nz, ny, nx)


def random_field(rng, shape, density):
    return rng.random(shape) < density


def round_trip_all(base_field, new_field, shifts):
    """Every method's payload decodes to the new plane; returns the payloads."""
    nz, ny, nx = base_field.shape
    base, new = bitplanes.pack(base_field), bitplanes.pack(new_field)
    shifted = cells.shift_plane(base, shifts, nx)
    payloads = CellCompressor().delta_payloads(shifted, new, nx)
    assert set(payloads) == set(Method)
    for method, payload in payloads.items():
        assert payload[0] == method
        out = cells.apply_delta(base, base_field.shape, shifts, payload)
        assert out.dtype == np.uint32 and out.shape == new.shape
        np.testing.assert_array_equal(out, new, err_msg=method.name)
    best = CellCompressor().delta(shifted, new, nx)
    assert len(best) == min(len(payloads[m]) for m in (Method.XOR, Method.POSITIONS, Method.SPLIT))
    return payloads


@pytest.mark.parametrize("shape", SHAPES)
def test_shift_plane_is_the_reference_wind(shape):
    rng = np.random.default_rng(1)
    field = random_field(rng, shape, 0.4)
    nx = shape[2]
    for shifts in (np.zeros(shape[0], int), rng.integers(-nx - 2, nx + 3, shape[0]), np.full(shape[0], nx), np.full(shape[0], -1)):
        out = cells.shift_plane(bitplanes.pack(field), shifts, nx)
        np.testing.assert_array_equal(out, bitplanes.pack(wind(field, shifts)))
        assert bitplanes.padding_clear(out, nx)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("density", [0.0, 0.01, 0.3, 1.0])
def test_random_round_trips(shape, density):
    rng = np.random.default_rng(int(density * 100) + shape[2])
    base = random_field(rng, shape, 0.3)
    shifts = rng.integers(-3, 4, shape[0])
    flips = random_field(rng, shape, density)
    new = wind(base, shifts) ^ flips
    payloads = round_trip_all(base, new, shifts)
    if density == 0.0:   # an empty delta is a few bytes whatever the grid
        assert len(payloads[Method.POSITIONS]) == 5 and len(payloads[Method.SPLIT]) == 9


def test_full_flips_and_empty_planes():
    shape = (5, 19, 37)
    empty, full = np.zeros(shape, bool), np.ones(shape, bool)
    round_trip_all(empty, full, np.zeros(5, int))          # every cell flips
    round_trip_all(full, empty, np.zeros(5, int))
    round_trip_all(full, full, np.array([1, -1, 0, 40, -40]))   # cells entering from outside are 0
    payloads = round_trip_all(empty, empty, np.ones(5, int))
    assert len(payloads[Method.RUNS]) == 5


def test_real_planes_round_trip_and_the_split_method_is_smallest():
    scene = default_scene()
    sim = ReferenceSimulation(scene)
    sim.step(30)
    sizes = {m: 0 for m in Method}
    for _ in range(4):
        t, base = sim.tick, sim.state().cld
        sim.step()
        payloads = round_trip_all(base, sim.state().cld, scene.wind_shifts(t))
        for m, p in payloads.items():
            sizes[m] += len(p)
    assert sizes[Method.SPLIT] < sizes[Method.POSITIONS] < sizes[Method.XOR]


def test_varints_round_trip_at_the_edges():
    values = np.array([0, 1, 127, 128, 16383, 16384, 2**27 - 1, 2**35 - 1], dtype=np.int64)
    raw = varint_streams.varints(values)
    np.testing.assert_array_equal(varint_streams.parse_varints(raw, len(values), 2**35, "test"), values)
    assert varint_streams.varints(np.array([300])) == bytes([0xAC, 0x02])


# -- keyframes ----------------------------------------------------------------------------

def window(rng, shape, count):
    """``count`` planes newest first, each the wind of the last with some flips, and the steps' shifts."""
    field = random_field(rng, shape, 0.2)
    chron, steps = [bitplanes.pack(field)], []
    for _ in range(count - 1):
        shifts = rng.integers(-2, 3, shape[0])
        field = wind(field, shifts) ^ random_field(rng, shape, 0.02)
        chron.append(bitplanes.pack(field))
        steps.append(shifts)
    return chron[::-1], steps[::-1]


@pytest.mark.parametrize("shape", SHAPES)
def test_keyframe_round_trip(shape):
    rng = np.random.default_rng(shape[2])
    planes, steps = window(rng, shape, 3)
    payload = CellCompressor().keyframe(planes, steps, shape[2])
    kf = cells.decode_keyframe(payload, shape, frames=3)
    assert kf.spread is None and len(kf.planes) == 3
    for got, want in zip(kf.planes, planes):
        np.testing.assert_array_equal(got, want)
    # any shifts decode exactly (they only make the payload small)
    wrong = CellCompressor().keyframe(planes, [np.zeros(shape[0], int)] * 2, shape[2])
    for got, want in zip(cells.decode_keyframe(wrong, shape, frames=3).planes, planes):
        np.testing.assert_array_equal(got, want)


def test_keyframe_with_a_spread_state():
    shape, frames, spread = (4, 8, 40), 2, 3
    state = SpreadState(older_age=5, newer_age=2, published_age=0, job_age=None)
    planes, steps = window(np.random.default_rng(3), shape, cells.keyframe_planes(frames, state))
    payload = CellCompressor().keyframe(planes, steps, shape[2], state)
    kf = cells.decode_keyframe(payload, shape, frames=frames, spread=spread)
    assert kf.spread == state and len(kf.planes) == 7
    for got, want in zip(kf.planes, planes):
        np.testing.assert_array_equal(got, want)
    running = SpreadState(older_age=5, newer_age=2, published_age=2, job_age=1)
    planes, steps = window(np.random.default_rng(4), shape, 7)
    assert cells.decode_keyframe(CellCompressor().keyframe(planes, steps, 40, running), shape, frames, spread).spread == running


def test_keyframe_states_of_a_spread_pipeline_fit_the_bounds():
    """Replay the pipeline's spread bookkeeping (server/sim/pipeline.py) and check every state the decoder must accept."""
    oldest = {}
    for spread in range(2, 17):
        for restart in range(0, 2 * spread):
            published, job, older, newer = restart, None, restart, restart
            for tick in range(restart + 1, restart + 6 * spread):
                if tick % spread == 0:
                    job = tick
                if job is not None and tick - job == spread - 1:
                    older, newer, published, job = newer, job, tick, None
                state = SpreadState(tick - older, tick - newer, tick - published, None if job is None else tick - job)
                cells.check_spread_state(state, spread)
                oldest[spread] = max(oldest.get(spread, 0), state.older_age)
        # the bound is tight, and a state at it still round-trips
        assert oldest[spread] == 3 * spread - 2
        with pytest.raises(CellCodecError, match="impossible spread state"):
            cells.check_spread_state(SpreadState(3 * spread - 1, 0, 0), spread)
    state = SpreadState(3 * 16 - 2, 20, 5, 3)
    planes = cells.keyframe_planes(16, state)
    assert planes == cells.MAX_KEYFRAME_PLANES
    payload = CellCompressor().keyframe([np.zeros((1, 1, 1), np.uint32)] * planes, [[0]] * (planes - 1), 1, state)
    assert cells.decode_keyframe(payload, (1, 1, 1), frames=16, spread=16).spread == state


# -- bad payloads ---------------------------------------------------------------------------

SHAPE = (5, 19, 37)
CELLS = 5 * 19 * 37


def zstd(data: bytes) -> bytes:
    return zstandard.ZstdCompressor(write_content_size=True).compress(data)


def stream(count: int, frame: bytes) -> bytes:
    return struct.pack("<II", count, len(frame)) + frame


def bomb(size: int) -> bytes:
    """A zstd frame header declaring ``size`` bytes, with one empty raw block (a zip bomb's promise)."""
    return b"\x28\xb5\x2f\xfd" + bytes([0xE0]) + struct.pack("<Q", size) + b"\x01\x00\x00"


def valid_payloads():
    rng = np.random.default_rng(5)
    base = random_field(rng, SHAPE, 0.3)
    new = base ^ random_field(rng, SHAPE, 0.05)
    return bitplanes.pack(base), CellCompressor().delta_payloads(bitplanes.pack(base), bitplanes.pack(new), SHAPE[2])


MALFORMED = {
    "empty": b"",
    "unknown method": b"\x07",
    "xor without frame": b"\x00",
    "xor not zstd": b"\x00hello world",
    "xor wrong size": b"\x00" + zstd(bytes(100)),
    "xor bomb": b"\x00" + bomb(10**12),
    "xor no content size": b"\x00" + zstandard.ZstdCompressor(write_content_size=False).compress(bytes(bitplanes.plane_bytes(SHAPE))),
    "xor padding bits": b"\x00" + zstd(np.full(bitplanes.plane_shape(SHAPE), 0xFFFFFFFF, "<u4").tobytes()),
    "xor trailing": b"\x00" + zstd(bytes(bitplanes.plane_bytes(SHAPE))) + b"\x00",
    "positions truncated count": b"\x01\x00\x00",
    "positions too many": b"\x01" + struct.pack("<I", CELLS + 1),
    "positions huge count": b"\x01" + struct.pack("<I", 2**32 - 1),
    "positions frame past the end": b"\x01" + struct.pack("<II", 1, 1000) + zstd(b"\x00"),
    "positions bomb": b"\x01" + stream(3, bomb(2**40)),
    "positions content larger than count allows": b"\x01" + stream(2, zstd(bytes(100))),
    "positions outside the grid": b"\x01" + stream(1, zstd(varint_streams.varints(np.array([CELLS])))),
    "positions gaps run outside the grid": b"\x01" + stream(2, zstd(varint_streams.varints(np.array([CELLS - 1, 0])))),
    "positions fewer numbers than count": b"\x01" + stream(3, zstd(varint_streams.varints(np.array([1, 2])) + b"\x80")),
    "positions unterminated": b"\x01" + stream(1, zstd(b"\x81\x81")),
    "positions overlong": b"\x01" + stream(1, zstd(b"\x81\x00")),
    "positions trailing": b"\x01" + stream(1, zstd(b"\x01")) + b"x",
    "positions second zstd frame": b"\x01" + stream(1, zstd(b"\x01") + zstd(bytes(1 << 20))),
    "runs odd": b"\x02" + stream(1, zstd(b"\x01")),
    "runs past the grid": b"\x02" + stream(2, zstd(varint_streams.varints(np.array([CELLS, 0])))),
    "runs ones past the grid": b"\x02" + stream(2, zstd(varint_streams.varints(np.array([CELLS - 1, 1])))),
    "split deaths without set cells room": b"\x03" + stream(1, zstd(varint_streams.varints(np.array([CELLS])))) + struct.pack("<I", 0),
    "split births missing": b"\x03" + struct.pack("<I", 0),
    "split births outside": b"\x03" + struct.pack("<I", 0) + stream(1, zstd(varint_streams.varints(np.array([CELLS])))),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_deltas_are_refused(name):
    base = np.zeros(bitplanes.plane_shape(SHAPE), np.uint32)
    with pytest.raises(CellCodecError) as info:
        cells.decode_changes(MALFORMED[name], SHAPE, base)
    assert isinstance(info.value, ProtocolError) and info.value.code in (ErrorCode.BAD_FRAME, ErrorCode.TOO_LARGE)
    assert "cell delta" in str(info.value)


def test_streams_read_a_byte_and_three_values_at_a_time_decode_and_refuse_alike(monkeypatch):
    """Streams are decompressed and parsed in bounded pieces (what bounds a viewer's memory): with pieces of
    one compressed byte and chunks of three values, every round trip and every refusal above stands."""
    monkeypatch.setattr(varint_streams, "STREAM_PIECE_BYTES", 1)
    monkeypatch.setattr(varint_streams, "STREAM_CHUNK_VALUES", 3)
    for shape in SHAPES:
        for density in (0.0, 0.01, 0.3, 1.0):
            test_random_round_trips(shape, density)
    test_full_flips_and_empty_planes()
    for name in sorted(MALFORMED):
        test_malformed_deltas_are_refused(name)


def test_a_stream_of_every_cell_costs_a_chunk_of_scratch_not_the_grid():
    """A positions stream naming every cell of a large grid compresses to a few hundred bytes; decoding it
    takes scratch of a chunk of values, not bytes per cell (tracemalloc: NumPy reports its buffers)."""
    import tracemalloc

    shape = (64, 256, 256)
    cells_ = shape[0] * shape[1] * shape[2]
    payload = b"\x01" + stream(cells_, zstd(bytes(cells_)))          # every gap 0: every cell flips
    assert len(payload) < 8192
    base = np.zeros(bitplanes.plane_shape(shape), np.uint32)
    tracemalloc.start()
    try:
        out = cells.decode_changes(payload, shape, base)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert bitplanes.unpack(out, shape[2]).all()
    plane = bitplanes.plane_bytes(shape)
    assert peak < 2 * plane + 64 * varint_streams.STREAM_CHUNK_VALUES + (8 << 20), (peak, plane)


def test_bombs_are_refused_as_too_large_before_decompressing():
    base = np.zeros(bitplanes.plane_shape(SHAPE), np.uint32)
    for name in ("xor bomb", "positions bomb", "positions huge count"):
        with pytest.raises(CellCodecError) as info:
            cells.decode_changes(MALFORMED[name], SHAPE, base)
        assert info.value.code is ErrorCode.TOO_LARGE, name


def test_every_truncation_and_mutation_is_refused_or_decodes_in_bounds():
    base, payloads = valid_payloads()
    rng = np.random.default_rng(6)
    for method, payload in payloads.items():
        for n in range(len(payload)):
            with pytest.raises(CellCodecError):
                cells.decode_changes(payload[:n], SHAPE, base)
        for _ in range(150):
            mutated = bytearray(payload)
            for i in rng.integers(0, len(payload), rng.integers(1, 4)):
                mutated[i] = rng.integers(0, 256)
            try:
                out = cells.decode_changes(bytes(mutated), SHAPE, base)
            except CellCodecError:
                continue
            assert out.shape == base.shape and bitplanes.padding_clear(out, SHAPE[2]), method.name


def test_malformed_keyframes_are_refused():
    rng = np.random.default_rng(7)
    planes, steps = window(rng, SHAPE, 2)
    good = CellCompressor().keyframe(planes, steps, SHAPE[2])
    cells.decode_keyframe(good, SHAPE, frames=2)
    spread_state = CellCompressor().keyframe(*window(rng, SHAPE, 4), SHAPE[2], SpreadState(2, 1, 0, None))
    cases = {
        "wrong plane count for the window": (good, dict(frames=3)),
        "spread state missing": (good, dict(frames=2, spread=2)),
        "spread state where none is expected": (spread_state, dict(frames=2)),
        "impossible spread state": (spread_state[:3] + struct.pack("<IIII", 2, 3, 0, cells.NO_JOB) + spread_state[19:], dict(frames=2, spread=2)),
        "job older than the publication": (spread_state[:3] + struct.pack("<IIII", 2, 1, 0, 0) + spread_state[19:], dict(frames=2, spread=2)),
        "bad flags": (b"\x04" + good[1:], dict(frames=2)),
        "huge plane count": (b"\x00\xff\xff" + good[3:], dict(frames=2)),
        "truncated": (good[:-1], dict(frames=2)),
        "trailing": (good + b"\x00", dict(frames=2)),
        "a plane for another grid": (good, dict(frames=2, shape=(5, 19, 36))),
    }
    for name, (payload, kw) in cases.items():
        shape = kw.pop("shape", SHAPE)
        with pytest.raises(CellCodecError, match="cell (keyframe|delta)"):
            cells.decode_keyframe(payload, shape, **kw)
    for n in range(0, len(good), 7):
        with pytest.raises(CellCodecError):
            cells.decode_keyframe(good[:n], SHAPE, frames=2)


def test_encoder_refuses_what_it_cannot_describe():
    c = CellCompressor()
    with pytest.raises(ValueError, match="zstd level"):
        CellCompressor(level=40)
    with pytest.raises(ValueError, match="wind steps"):
        c.keyframe([np.zeros((1, 1, 1), np.uint32)] * 2, [], 1)
    with pytest.raises(ValueError, match="do not match"):
        c.delta(np.zeros((1, 1, 1), np.uint32), np.zeros((1, 1, 2), np.uint32), 1)


def test_a_stream_frame_that_needs_a_large_window_is_refused_before_decompressing():
    """fzstd and libzstd allocate a streaming frame's window (its content size when single-segment): capped at 8 MiB."""
    import zstandard

    from flatcloud.proto import limits

    nz, ny, nx = 160, 256, 256
    n = nz * ny * nx                                     # every cell flips: gaps of 0, one byte each (10 MiB)
    huge = zstandard.ZstdCompressor(level=22, write_content_size=True).compress(bytes(n))
    assert zstandard.get_frame_parameters(huge).window_size > limits.MAX_STREAM_WINDOW_BYTES
    payload = b"\x01" + n.to_bytes(4, "little") + len(huge).to_bytes(4, "little") + huge
    base = np.zeros(bitplanes.plane_shape((nz, ny, nx)), np.uint32)
    with pytest.raises(cells.CellCodecError, match="has a window of 10485760 bytes, a stream may have at most 8388608") as err:
        cells.decode_changes(payload, (nz, ny, nx), base)
    assert err.value.code is ErrorCode.TOO_LARGE
    # the server caps the window of such a stream, and it decodes
    flat = cells.CellCompressor(22).delta_payloads(base, ~base & np.uint32(0xFFFFFFFF), nx, [cells.Method.POSITIONS])
    frame = flat[cells.Method.POSITIONS][9:]
    assert zstandard.get_frame_parameters(frame).window_size <= limits.MAX_STREAM_WINDOW_BYTES
    assert bitplanes.unpack(cells.decode_changes(flat[cells.Method.POSITIONS], (nz, ny, nx), base), nx).all()
