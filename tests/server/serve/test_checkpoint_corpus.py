"""Crafted checkpoints (valid checksum, hostile contents) are skipped with a reason, never crash;
the directory lock, scene mismatch, pruning and failed writes."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import subprocess
import sys

import numpy as np
import pytest

from helpers import TESTS, make_scene
from flatcloud.commands import main
from flatcloud.server.serve.checkpoint import (
    MAGIC, CheckpointError, expected_buffers, list_checkpoints, load_key, newest_valid, read_checkpoint, resume_point,
)
from flatcloud.server.serve.checkpoint_writer import CheckpointWriter, write_checkpoint
from flatcloud.server.sim.pipeline import Pipeline

SCENE = make_scene((33, 12, 7), spread=3, frames=3)


def members(path) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(path.read_bytes()[40:]), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def forge(path, arrays: dict) -> None:
    """Rewrite ``path`` with ``arrays`` and a checksum that passes (what anyone who can write the directory can do)."""
    body = io.BytesIO()
    np.savez(body, **arrays)
    payload = body.getvalue()
    path.write_bytes(MAGIC + hashlib.blake2b(payload, digest_size=32).digest() + payload)


def scene_bytes(doc) -> np.ndarray:
    return np.frombuffer(json.dumps(doc).encode(), np.uint8)


def with_meta(a, **fields):
    meta = a["meta"].copy()
    for i, name in enumerate(("tick", "growth", "published", "job_start", "z_done")):
        meta[i] = fields.get(name, meta[i])
    return dict(a, meta=meta)


@pytest.fixture
def two(tmp_path):
    """A directory with a good checkpoint at tick 19 and one at tick 22 (spread job in progress) to be crafted."""
    p = Pipeline(SCENE)
    p.step(19)
    write_checkpoint(tmp_path, p)
    p.step(3)
    return tmp_path, write_checkpoint(tmp_path, p)


def deep_json(n):
    return np.frombuffer(b'{"grid": ' + b"[" * n + b"]" * n + b"}", np.uint8)


CRAFTS = {
    "job outside the grid": lambda a: with_meta(a, job_start=22 - 10**6),
    "z_done past nz": lambda a: with_meta(a, z_done=10**9),
    "negative tick": lambda a: with_meta(a, tick=-5),
    "huge tick": lambda a: with_meta(a, tick=2**63 - 1),
    "published after tick": lambda a: with_meta(a, published=10**12),
    "growth flag": lambda a: with_meta(a, growth=7),
    "meta wrong dtype": lambda a: dict(a, meta=a["meta"].astype(np.float64)),
    "meta wrong shape": lambda a: dict(a, meta=a["meta"][:3]),
    "ring too short": lambda a: dict(a, ring=a["ring"][:-4]),
    "ring wrong dtype": lambda a: dict(a, ring=a["ring"].view(np.uint32)),
    "cld missing": lambda a: {k: v for k, v in a.items() if k != "cld"},
    "extra member": lambda a: dict(a, evil=np.zeros(3)),
    "object array": lambda a: dict(a, hum=np.array([None, 1], dtype=object)),
    "padding bits": lambda a: dict(a, cld=np.full_like(a["cld"], 0xFF)),
    "scene not json": lambda a: dict(a, scene=np.frombuffer(b"\xff\xfe{", np.uint8)),
    "scene nested deep": lambda a: dict(a, scene=deep_json(100000)),
    "scene a list": lambda a: dict(a, scene=scene_bytes([1, 2])),
    "scene invalid": lambda a: dict(a, scene=scene_bytes({"grid": {"size": [0, -1, 10**400]}})),
    "scene of another grid": lambda a: dict(a, scene=scene_bytes({"grid": {"size": [8, 8, 8]}})),
    "scene huge": lambda a: dict(a, scene=np.zeros(8 << 20, np.uint8)),
    "epoch negative": lambda a: dict(a, epoch=np.int64(-1)),
    "epoch array": lambda a: dict(a, epoch=np.arange(3)),
    "source not utf-8": lambda a: dict(a, source=np.frombuffer(b"\xff", np.uint8)),
    "tick not the name's": lambda a: with_meta(a, tick=21, published=21, job_start=21, z_done=0),
}


@pytest.mark.parametrize("craft", CRAFTS, ids=list(CRAFTS))
def test_crafted_checkpoint_is_skipped_for_the_previous_one(two, caplog, craft):
    directory, newest = two
    forge(newest, CRAFTS[craft](members(newest)))
    with pytest.raises(CheckpointError) as info:
        read_checkpoint(newest)
    assert str(newest) in str(info.value)
    with caplog.at_level(logging.WARNING, logger="flatcloud.server"):
        ck = newest_valid(directory)
    assert ck.tick == 19
    assert f"skipping checkpoint {newest.name}: " in caplog.text and "trying the previous one" in caplog.text


def test_an_unforged_checkpoint_passes_the_corpus_checks(two):
    directory, newest = two
    forge(newest, members(newest))               # rewritten, contents unchanged
    assert read_checkpoint(newest).tick == 22


@pytest.mark.parametrize("scene", [SCENE, make_scene((40, 9, 5), spread=1), make_scene((31, 6, 33), spread=16, frames=16, radius=8),
                                   make_scene((5, 5, 5), effects=("growth",))], ids=["spread", "plain", "widest", "no smoothing"])
def test_expected_buffers_match_the_pipeline(scene):
    p = Pipeline(scene)
    assert expected_buffers(scene) == {k: v.size for k, v in p._buffers_to_save().items()}


def test_job_outside_the_grid_no_longer_crashes_sim_resume(two):
    """Before validation this checkpoint segfaulted ``sim --resume`` (exit 139)."""
    directory, newest = two
    forge(newest, with_meta(members(newest), job_start=22 - 10**6))
    for old in list_checkpoints(directory)[1:]:
        old.unlink()
    proc = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--resume", str(directory), "--ticks", "5"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "spread job" in proc.stderr and "can be resumed" in proc.stderr and "Traceback" not in proc.stderr


# -- the directory ------------------------------------------------------------------

def test_a_second_writer_on_a_directory_is_refused(tmp_path):
    with CheckpointWriter(tmp_path):
        with pytest.raises(CheckpointError, match=f"{tmp_path}: another process .*holds .lock"):
            CheckpointWriter(tmp_path)
        proc = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--ticks", "2", "--checkpoint", str(tmp_path)],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2 and "another process" in proc.stderr and "Traceback" not in proc.stderr
    CheckpointWriter(tmp_path).close()           # released: the next one gets it


def test_serve_refuses_a_directory_another_server_holds(tmp_path):
    import asyncio

    from flatcloud.server.serve.service import WeatherService

    async def scenario():
        async with WeatherService(make_scene((16, 8, 4)), port=0, max_ticks=0, checkpoint_dir=str(tmp_path)):
            with pytest.raises(CheckpointError, match="another process"):
                await WeatherService(make_scene((16, 8, 4)), port=0, checkpoint_dir=str(tmp_path)).start()

    asyncio.run(scenario())


def test_another_scene_is_refused_with_how_to_resume_or_start_fresh(tmp_path, capsys):
    ck = tmp_path / "ck"
    assert main(["sim", "--ticks", "5", "--checkpoint", str(ck)]) == 0
    other = tmp_path / "other.toml"
    other.write_text("[grid]\nsize = [64, 64, 32]\n[sim]\nseed = 8\n")            # same grid, other weather
    assert main(["sim", str(other), "--resume", str(ck), "--ticks", "3"]) == 2
    err = capsys.readouterr().err
    assert "another scene" in err and "omit the scene" in err and "another checkpoint directory or remove" in err
    proc = subprocess.run([sys.executable, "-m", "flatcloud", "serve", str(other), "--port", "0", "--ticks", "2", "--checkpoint", str(ck)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "another scene" in proc.stderr and "Traceback" not in proc.stderr
    default = tmp_path / "default.toml"
    from flatcloud.server.sim.scene import default_scene_text
    default.write_text(default_scene_text())
    assert main(["sim", str(default), "--resume", str(ck), "--ticks", "3"]) == 0   # the same scene, another path


def test_run_time_changes_still_resume_with_the_original_scene(tmp_path):
    from dataclasses import replace

    scene = make_scene((16, 8, 4))
    p = Pipeline(scene)
    with CheckpointWriter(tmp_path) as w:
        w.start_fresh(scene)
        p.set_scene(replace(scene, p_ext=0.5))   # an admin change
        p.step(3)
        w.write(p)
    found = resume_point(tmp_path, scene, scene_was_given=True)
    assert found.tick == 3 and found.scene.p_ext == 0.5 and found.base_scene == scene


def test_sim_checkpoint_never_deletes_what_it_just_wrote(tmp_path, capsys):
    ck = tmp_path / "ck"
    assert main(["sim", "--ticks", "100", "--checkpoint", str(ck), "--checkpoint-every", "20"]) == 0
    before = [p.name for p in list_checkpoints(ck)]
    assert main(["sim", "--ticks", "40", "--checkpoint", str(ck), "--checkpoint-every", "20"]) == 2   # a fresh run into it
    assert "already holds checkpoints" in capsys.readouterr().err
    assert [p.name for p in list_checkpoints(ck)] == before


def test_pruning_keeps_newer_checkpoints_and_the_one_just_written(tmp_path):
    p = Pipeline(make_scene((16, 8, 4)))
    (tmp_path / "ckpt-000000000900.fcp").write_bytes(b"a damaged newer file")
    for _ in range(5):
        p.step(10)
        written = write_checkpoint(tmp_path, p)
        assert written.exists()
    assert [x.name for x in list_checkpoints(tmp_path)] == ["ckpt-000000000900.fcp", "ckpt-000000000050.fcp",
                                                            "ckpt-000000000040.fcp", "ckpt-000000000030.fcp"]


def test_a_directory_replaced_by_a_file_gives_a_clean_error(tmp_path):
    p = Pipeline(make_scene((16, 8, 4)))
    d = tmp_path / "ck"
    with CheckpointWriter(d) as w:
        w.write(p)
        for f in d.iterdir():
            f.unlink()
        d.rmdir()
        d.write_text("not a directory")
        with pytest.raises(CheckpointError, match="cannot write checkpoint"):
            w.write(p)
    assert d.read_text() == "not a directory"
    with pytest.raises(CheckpointError, match="not a directory"):
        CheckpointWriter(d)


def test_a_full_disk_gives_a_clean_error_and_no_partial_file(tmp_path):
    """RLIMIT_FSIZE makes the write fail as a full disk would (EFBIG instead of ENOSPC)."""
    code = f"""
import resource, signal
from helpers import make_scene
from flatcloud.server.serve.checkpoint import CheckpointError
from flatcloud.server.serve.checkpoint_writer import write_checkpoint
from flatcloud.server.sim.pipeline import Pipeline
p = Pipeline(make_scene((64, 32, 16)))
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    write_checkpoint({str(tmp_path)!r}, p)
except CheckpointError as exc:
    print("refused:", exc)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=str(TESTS))
    assert proc.returncode == 0, proc.stderr
    assert "refused:" in proc.stdout and "cannot write checkpoint" in proc.stdout
    assert list(tmp_path.iterdir()) == []        # the temporary file is gone too


# -- the key -------------------------------------------------------------------------

def test_keyed_checkpoints_refuse_forgeries_and_unkeyed_files(tmp_path, caplog):
    keyfile = tmp_path / "key"
    keyfile.write_bytes(os.urandom(32))
    keyfile.chmod(0o600)
    key = load_key(keyfile, tmp_path / "ck")
    d = tmp_path / "ck"
    p = Pipeline(make_scene((16, 8, 4)))
    p.step(4)
    write_checkpoint(d, p, key=key)
    p.step(4)
    newest = write_checkpoint(d, p, key=key)
    assert read_checkpoint(newest, key).tick == 8
    forge(newest, members(newest))                # a valid unkeyed checksum over the same contents
    with pytest.raises(CheckpointError, match="without a checkpoint key"):
        read_checkpoint(newest, key)
    data = bytearray(newest.read_bytes())
    data[:8] = b"FLATCKK1"                        # claims to be keyed, the digest is not a MAC
    newest.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        read_checkpoint(newest, key)
    with pytest.raises(CheckpointError, match="pass the same --checkpoint-key"):
        read_checkpoint(list_checkpoints(d)[1])
    assert newest_valid(d, key).tick == 4


def test_key_files_are_checked(tmp_path):
    key = tmp_path / "key"
    key.write_bytes(os.urandom(32))
    key.chmod(0o644)
    with pytest.raises(CheckpointError, match="chmod 600"):
        load_key(key)
    key.chmod(0o600)
    with pytest.raises(CheckpointError, match="outside the checkpoint directory"):
        load_key(key, tmp_path)
    key.write_bytes(b"short")
    with pytest.raises(CheckpointError, match="16..4096 bytes"):
        load_key(key)


def test_a_keyless_start_on_keyed_checkpoints_is_refused_and_loses_nothing(tmp_path, capsys):
    """Issue 19, item 4: a start without --checkpoint-key used to skip every keyed checkpoint, restart at tick 0 and
    prune them all with its own; it is bad input now, naming the flag, and the files stay."""
    keyfile = tmp_path / "key"
    keyfile.write_bytes(os.urandom(32))
    keyfile.chmod(0o600)
    d = tmp_path / "ck"
    assert main(["sim", "--ticks", "4", "--checkpoint", str(d), "--checkpoint-every", "2", "--checkpoint-key", str(keyfile)]) == 0
    before = sorted(p.name for p in d.iterdir())
    capsys.readouterr()
    assert main(["sim", "--ticks", "4", "--resume", str(d), "--checkpoint", str(d), "--checkpoint-every", "2"]) == 2
    assert "written with a checkpoint key; start with --checkpoint-key" in capsys.readouterr().err
    assert sorted(p.name for p in d.iterdir()) == before
    assert main(["sim", "--ticks", "2", "--resume", str(d), "--checkpoint-key", str(keyfile)]) == 0     # the key still resumes


def test_a_keyed_start_on_unkeyed_checkpoints_is_refused_and_loses_nothing(tmp_path, capsys):
    keyfile = tmp_path / "key"
    keyfile.write_bytes(os.urandom(32))
    keyfile.chmod(0o600)
    d = tmp_path / "ck"
    assert main(["sim", "--ticks", "4", "--checkpoint", str(d), "--checkpoint-every", "2"]) == 0
    before = sorted(p.name for p in d.iterdir())
    capsys.readouterr()
    assert main(["sim", "--ticks", "4", "--resume", str(d), "--checkpoint", str(d), "--checkpoint-every", "2",
                 "--checkpoint-key", str(keyfile)]) == 2
    assert "written without a checkpoint key" in capsys.readouterr().err
    assert sorted(p.name for p in d.iterdir()) == before


def test_temporary_files_a_killed_writer_left_are_removed_at_start(tmp_path):
    """Issue 19, item 7: SIGKILL mid-write left .ckpt-*.tmp.fcp files that no restart removed."""
    from flatcloud.server.serve.checkpoint_writer import CheckpointWriter

    d = tmp_path / "ck"
    d.mkdir()
    stale = [d / ".ckpt-000000000100.a1b2c3.tmp.fcp", d / ".ckpt-000000000200.zz_9.tmp.fcp"]
    kept = [d / "notes.txt", d / ".ckpt-000000000100.tmp", d / "ckpt-000000000100.fcp"]
    for p in stale + kept:
        p.write_bytes(b"x")
    with CheckpointWriter(d):
        assert not any(p.exists() for p in stale)
        assert all(p.exists() for p in kept)
