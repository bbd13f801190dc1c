"""Recordings (flatcloud/recording): what ``record`` writes, that standard MCAP tools read it, that a recorder killed
mid-write leaves a readable file, and that truncated, corrupt or foreign files are refused with a clear error."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from flatcloud.proto import messages
from flatcloud.recording.format import SEEK, STREAM, Reader, RecordingError
from helpers import record_live, small_scene, start_daemon, wait_for_port_file

TICKS = 60


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "sky.mcap"
    stats = record_live(path, replace(small_scene(tick_hz=50.0), source="<recording test>"), TICKS, keyframe_every=15)
    return path, stats


def test_a_recording_holds_the_stream_and_seek_points(recording):
    path, stats = recording
    assert stats.frames == TICKS + 1 and stats.hash_mismatches == 0 and stats.seek_points == 5 and stats.own_keyframes == 4
    with Reader(path) as r:
        assert r.info.codec == "cells" and r.info.keyframe_every == 15 and not r.truncated
        points, segments = r.index()
        assert [p.tick for p in points] == [stats.first + 15 * i for i in range(5)] and segments == [[stats.first, stats.last]]
        assert r.scan() == (points, segments)
        entries = list(r.entries())
    stream = [e.message for e in entries if e.channel == STREAM]
    assert isinstance(stream[0], messages.Welcome) and isinstance(stream[1], messages.CellKeyframe)
    assert [m.tick for m in stream[2:]] == list(range(stats.first + 1, stats.last + 1))
    assert all(isinstance(m, messages.CellDelta) for m in stream[2:])
    seek = [e.message for e in entries if e.channel == SEEK]
    assert [type(m).__name__ for m in seek] == ["SceneUpdate", "CellKeyframe"] * 5
    times = [e.log_time for e in entries]
    assert times == sorted(times)


def test_standard_mcap_readers_decode_it_with_the_embedded_schema(recording):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path, stats = recording
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "flatcloud"
        bodies = [(channel.topic, schema.name, decoded.WhichOneof("body"))
                  for schema, channel, _, decoded in reader.iter_decoded_messages()]
    assert bodies[0] == ("/flatcloud/stream", "flatcloud.v1.Frame", "welcome")
    assert sum(b[2] == "cell_delta" for b in bodies) == TICKS


def test_a_truncated_file_reads_up_to_its_last_complete_chunk(recording, tmp_path):
    path, _ = recording
    data = path.read_bytes()
    with Reader(path) as r:
        full = [(e.channel, e.data) for e in r.entries()]
    cut = tmp_path / "cut.mcap"
    for size in range(64, len(data), max(1, len(data) // 40)):
        cut.write_bytes(data[:size])
        try:
            with Reader(cut) as r:
                got = [(e.channel, e.data) for e in r.entries()]
                assert r.truncated
        except RecordingError as exc:
            assert "metadata" in str(exc) or "MCAP" in str(exc)          # cut before the metadata: not a recording yet
            continue
        assert got == full[:len(got)], f"cut at {size}: not a prefix of the file's messages"


def corpus(tmp_path, good: bytes) -> dict[str, bytes]:
    """Files a recording reader must refuse, by name."""
    from mcap.writer import Writer as McapWriter

    def mcap_file(profile="flatcloud", meta=None, payload=b"\x00junk", topic=STREAM):
        out = tmp_path / "x.mcap"
        with open(out, "wb") as f:
            w = McapWriter(f)
            w.start(profile, "test")
            if meta is not None:
                w.add_metadata("flatcloud", meta)
            sid = w.register_schema("flatcloud.v1.Frame", "protobuf", b"")
            cid = w.register_channel(topic, "protobuf", sid)
            w.add_message(cid, 1, payload, 1)
            w.finish()
        return out.read_bytes()
    ok_meta = {"format": "1", "codec": "cells", "source": "x", "keyframe_every": "10"}
    flipped = bytearray(good)
    middle = len(good) // 2
    flipped[middle:middle + 64] = bytes(b ^ 0x5A for b in flipped[middle:middle + 64])
    return {
        "empty": b"",
        "random": os.urandom(4096),
        "text": b"this is not a recording\n" * 10,
        "foreign profile": mcap_file(profile="ros2"),
        "no metadata": mcap_file(meta=None),
        "future format": mcap_file(meta={**ok_meta, "format": "9"}),
        "unknown codec": mcap_file(meta={**ok_meta, "codec": "jpeg"}),
        "bad keyframe_every": mcap_file(meta={**ok_meta, "keyframe_every": "many"}),
        "not a frame": mcap_file(meta=ok_meta, payload=b"\xff\xff\xff\xff"),
        "foreign channel": mcap_file(meta=ok_meta, payload=messages.encode(messages.Ping(1, 2)), topic="/camera"),
        "flipped bytes": bytes(flipped),
        "huge chunk": forged_chunk(good),
    }


def forged_chunk(good: bytes) -> bytes:
    """The file with every chunk claiming 2⁴⁰ bytes decompressed (a reader that believes it allocates a terabyte)."""
    import io

    from mcap.reader import SeekingReader

    data = bytearray(good)
    for chunk in SeekingReader(io.BytesIO(good)).get_summary().chunk_indexes:
        at = chunk.chunk_start_offset + 1 + 8 + 16            # opcode, record length, start and end times: the size
        data[at:at + 8] = (1 << 40).to_bytes(8, "little")
    return bytes(data)


def test_corrupt_and_foreign_files_are_refused_with_a_clear_error(recording, tmp_path):
    path, _ = recording
    for name, data in corpus(tmp_path, path.read_bytes()).items():
        bad = tmp_path / f"{name.replace(' ', '-')}.mcap"
        bad.write_bytes(data)
        with pytest.raises(RecordingError) as err:
            with Reader(bad) as r:
                for _ in r.entries():
                    pass
        assert str(bad) in str(err.value), name


def test_the_replay_command_refuses_them_in_one_line(recording, tmp_path):
    path, _ = recording
    files = corpus(tmp_path, path.read_bytes())
    for name in ("random", "foreign profile", "huge chunk", "not a frame"):
        bad = tmp_path / f"{name.replace(' ', '-')}.mcap"
        bad.write_bytes(files[name])
        out = subprocess.run([sys.executable, "-m", "flatcloud", "replay", str(bad), "--port", "0"], capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 2, (name, out.stderr[-500:])
        assert "Traceback" not in out.stderr and f"flatcloud: error: {bad}" in out.stderr, name


def test_a_recorder_killed_mid_write_leaves_a_file_that_replays(tmp_path):
    """SIGKILL, no chance to finish: no summary, no index; the file reads up to the last chunk the recorder closed
    (at least every second), and a replay serves it."""
    daemon, ports = start_daemon(tmp_path)
    out = tmp_path / "killed.mcap"
    try:
        rec = subprocess.Popen([sys.executable, "-m", "flatcloud", "record", f"ws://127.0.0.1:{ports[0]}", "--out", str(out),
                                "--keyframe-every", "10"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while (not out.exists() or out.stat().st_size < 4000) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.5)
        rec.send_signal(signal.SIGKILL)
        rec.wait()
    finally:
        daemon.terminate()
        daemon.wait()
    with Reader(out) as r:
        assert r.truncated and r.index() is None
        points, segments = r.scan()
        frames = [e for e in r.entries() if e.channel == STREAM and not isinstance(e.message, messages.Welcome)]
    assert len(points) >= 2 and len(frames) >= 20                       # 2.5 s at 20 Hz, less the open chunk
    port_file = tmp_path / "replay-port"
    replay = subprocess.Popen([sys.executable, "-m", "flatcloud", "replay", str(out), "--port", "0", "--port-file", str(port_file),
                               "--speed", "4"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port = wait_for_port_file(port_file, replay, 60)[0]
        watch = subprocess.run([sys.executable, "-m", "flatcloud", "watch", f"ws://127.0.0.1:{port}", "--ticks", "10", "--quiet"],
                               capture_output=True, text=True, timeout=60)
        assert watch.returncode == 0 and "0 hash mismatches" in watch.stdout, watch.stderr[-500:]
    finally:
        replay.terminate()
        replay.wait()


def test_record_refuses_bad_input_and_leaves_no_file(tmp_path):
    cases = [(["ws://127.0.0.1:1", "--out", str(tmp_path / "x.txt")], 2, "recordings are .mcap files"),
             (["ws://127.0.0.1:1", "--out", str(tmp_path / "gone.mcap"), "--no-such-flag"], 2, "unrecognized arguments"),
             (["ws://127.0.0.1:1", "--out", str(tmp_path / "gone.mcap"), "--ticks", "3", "--no-reconnect"], 3, "cannot reach")]
    for argv, code, text in cases:
        out = subprocess.run([sys.executable, "-m", "flatcloud", "record", *argv], capture_output=True, text=True, timeout=60)
        assert out.returncode == code and text in out.stderr and "Traceback" not in out.stderr, (argv, out.stderr[-400:])
    assert not (tmp_path / "gone.mcap").exists()


def test_a_tampered_index_is_refused_not_trusted(tmp_path):
    from mcap.writer import Writer as McapWriter

    bad = tmp_path / "bad-index.mcap"
    with open(bad, "wb") as f:
        w = McapWriter(f)
        w.start("flatcloud", "test")
        w.add_metadata("flatcloud", {"format": "1", "codec": "cells", "source": "x", "keyframe_every": "10"})
        w.add_metadata("flatcloud.index", {"seek": "[[0, 1]]", "segments": "[]", "frames": "0"})
        w.finish()
    with Reader(bad) as r, pytest.raises(RecordingError, match="corrupt flatcloud.index"):
        r.index()
