"""Checkpoints are never lost: all-invalid directories, pruning, full volumes, failed final checkpoints, rekeying.

A full volume is simulated by a quota on the checkpoint directory (``_write_file`` raises ENOSPC past
it): these machines cannot mount a small file system, and the code under test sees the same error.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import tracemalloc

import pytest

from helpers import make_scene, small_scene
from flatcloud.commands import main
from flatcloud.server.serve import checkpoint, checkpoint_writer
from flatcloud.server.serve.checkpoint import MAGIC, CheckpointError, list_checkpoints, read_checkpoint, resume_point
from flatcloud.server.serve.checkpoint_writer import CheckpointWriter, write_checkpoint
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.serve.service import WeatherService

SCENE = make_scene((20, 9, 5), spread=2, frames=2)


def names(folder) -> list[str]:
    return sorted(p.name for p in list_checkpoints(folder))


def quota(monkeypatch, folder, limit: int | None, failure: int = errno.ENOSPC):
    """Make writes into ``folder`` fail with ``failure`` once its files would pass ``limit`` bytes (None: always)."""
    real = checkpoint_writer._write_file

    def write(path, data):
        used = sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
        if limit is None or used + len(data) > limit:
            raise OSError(failure, os.strerror(failure))
        real(path, data)
    monkeypatch.setattr(checkpoint_writer, "_write_file", write)


def checkpoints_of(folder, ticks, scene=SCENE) -> int:
    """Write a checkpoint at each of ``ticks`` (increasing); the size of one."""
    p = Pipeline(scene)
    for tick in ticks:
        p.step(tick - p.tick)
        path = write_checkpoint(folder, p, keep=100)
    return path.stat().st_size


# -- a directory of invalid checkpoints ---------------------------------------------------

def test_serve_refuses_a_directory_whose_checkpoints_are_all_invalid(tmp_path, capsys):
    (tmp_path / "ckpt-000000000040.fcp").write_bytes(b"garbage")
    assert main(["serve", "--checkpoint", str(tmp_path), "--port", "0", "--ticks", "1"]) == 2
    err = capsys.readouterr().err
    assert "none of its 1 checkpoint(s) can be resumed (newest: " in err and "bad magic" in err and "--fresh" in err
    assert "Traceback" not in err and names(tmp_path) == ["ckpt-000000000040.fcp"]
    assert main(["serve", "--fresh", "--port", "0", "--ticks", "1"]) == 2
    assert "--fresh goes with --checkpoint DIR" in capsys.readouterr().err


def test_fresh_starts_beside_invalid_checkpoints_and_never_prunes_them(tmp_path, caplog):
    bad = ["ckpt-000000000001.fcp", "ckpt-000000000002.fcp", "ckpt-000000009999.fcp"]   # two where this run writes
    for name in bad:
        (tmp_path / name).write_bytes(MAGIC + b"\0" * 32 + b"damaged")

    async def run(fresh):
        async with WeatherService(small_scene(), port=0, checkpoint_dir=str(tmp_path), checkpoint_every=1, max_ticks=8,
                                  fresh=fresh) as svc:
            await svc.finished.wait()
        return svc

    with pytest.raises(CheckpointError, match="none of its 3 checkpoint"):
        asyncio.run(run(False))
    with caplog.at_level(logging.WARNING, logger="flatcloud.server"):
        svc = asyncio.run(run(True))
    assert svc.failure is None and svc.tick == 8
    left = names(tmp_path)
    assert left == ["ckpt-000000000006.fcp", "ckpt-000000000007.fcp", "ckpt-000000000008.fcp", "ckpt-000000009999.fcp"]
    kept = sorted(f.name.split(".kept-")[0] for f in tmp_path.iterdir() if ".kept-" in f.name)
    assert kept == bad[:2], "a file of another run was replaced or pruned"
    assert "ckpt-000000000001.fcp was not written by this run: kept as ckpt-000000000001.fcp.kept-" in caplog.text
    with pytest.raises(CheckpointError, match=r"--fresh, but ckpt-000000000008.fcp \(tick 8\) is a valid checkpoint"):
        asyncio.run(run(True))


def test_pruning_never_removes_a_file_it_cannot_verify(tmp_path, caplog):
    checkpoints_of(tmp_path, [1, 2, 3])
    damaged = tmp_path / "ckpt-000000000002.fcp"
    damaged.write_bytes(damaged.read_bytes()[:-1] + b"!")
    p = Pipeline(SCENE)
    p.step(4)
    with caplog.at_level(logging.WARNING, logger="flatcloud.server"):
        write_checkpoint(tmp_path, p, keep=1)
    assert names(tmp_path) == ["ckpt-000000000002.fcp", "ckpt-000000000004.fcp"]
    assert "not pruning checkpoint ckpt-000000000002.fcp: it does not verify" in caplog.text


def test_pruning_keeps_files_of_another_key(tmp_path):
    key = b"k" * 64
    checkpoints_of(tmp_path, [1, 2, 3])                       # unkeyed, then a keyed run beside them (by hand)
    p = Pipeline(SCENE)
    p.step(4)
    write_checkpoint(tmp_path, p, keep=1, key=key)
    assert names(tmp_path) == [f"ckpt-{t:012d}.fcp" for t in (1, 2, 3, 4)]


# -- reading ------------------------------------------------------------------------------

def test_a_huge_checkpoint_is_never_read_whole(tmp_path):
    path = tmp_path / "ckpt-000000000001.fcp"
    with open(path, "wb") as f:
        f.write(MAGIC + b"\0" * 32)
        f.truncate(64 << 20)                                   # 64 MiB of zeros behind a plausible header
    tracemalloc.start()
    try:
        with pytest.raises(CheckpointError, match="checksum mismatch"):
            read_checkpoint(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, f"reading took {peak >> 20} MiB"


def test_a_checkpoint_over_the_largest_size_is_refused_before_reading(tmp_path, monkeypatch):
    path = tmp_path / "ckpt-000000000001.fcp"
    with open(path, "wb") as f:
        f.truncate(1 << 20)
    monkeypatch.setattr(checkpoint, "MAX_CHECKPOINT_BYTES", 1 << 19)
    with pytest.raises(CheckpointError, match=r"1048576 bytes, more than any scene within the limits needs \(524288\)"):
        read_checkpoint(path)


# -- a full volume ------------------------------------------------------------------------

def test_a_full_volume_makes_room_from_this_runs_own_older_checkpoints(tmp_path, monkeypatch, caplog):
    size = checkpoints_of(tmp_path / "probe", [1])
    other = tmp_path / "ckpt-000000000000.fcp"                 # another run's file (unkeyed but damaged): never removed
    other.write_bytes(MAGIC + b"\0" * 32 + b"x" * 100)
    quota(monkeypatch, tmp_path, 2 * size + 300 + size // 2)  # room for the other file and two checkpoints
    p = Pipeline(SCENE)
    with CheckpointWriter(tmp_path, keep=3) as w, caplog.at_level(logging.WARNING, logger="flatcloud.server"):
        for tick in (1, 2, 3, 4):
            p.step(tick - p.tick)
            w.write(p)
    assert "is full: removed 1 of this run's older checkpoints to make room" in caplog.text
    assert names(tmp_path) == ["ckpt-000000000000.fcp", "ckpt-000000000003.fcp", "ckpt-000000000004.fcp"]
    assert read_checkpoint(tmp_path / "ckpt-000000000004.fcp").tick == 4


def test_a_volume_too_full_for_one_checkpoint_says_how_many_ticks_are_lost(tmp_path, monkeypatch):
    p = Pipeline(SCENE)
    with CheckpointWriter(tmp_path) as w:
        p.step(3)
        w.write(p)
        quota(monkeypatch, tmp_path, None)
        p.step(4)
        with pytest.raises(CheckpointError, match="No space left on device; a restart would resume from tick 3 and lose 4 ticks"):
            w.write(p)
    assert names(tmp_path) == ["ckpt-000000000003.fcp"] and not [f for f in os.listdir(tmp_path) if f.endswith(".tmp.fcp")]


@pytest.mark.parametrize("failure", [errno.ENOSPC, errno.EROFS, errno.EACCES], ids=["full", "read-only", "no access"])
def test_a_failed_final_checkpoint_exits_non_zero_naming_the_lost_ticks(tmp_path, monkeypatch, caplog, failure):
    quota(monkeypatch, tmp_path, None, failure)
    with caplog.at_level(logging.ERROR, logger="flatcloud.server"):
        code = main(["serve", "--checkpoint", str(tmp_path), "--checkpoint-every", "1000", "--port", "0", "--ticks", "5"])
    assert code == 1
    assert (f"stopped because the final checkpoint at tick 5 failed: {tmp_path}/ckpt-000000000005.fcp: cannot write checkpoint: "
            f"{os.strerror(failure)}; no checkpoint of this run is on disk: a restart would lose all 5 ticks") in caplog.text


def test_a_resumed_run_counts_its_lost_ticks_from_the_checkpoint_it_resumed(tmp_path, monkeypatch):
    scene = small_scene()

    async def run(ticks):
        async with WeatherService(scene, port=0, checkpoint_dir=str(tmp_path), checkpoint_every=1000, max_ticks=ticks) as svc:
            await svc.finished.wait()
        return svc

    assert asyncio.run(run(4)).failure is None
    quota(monkeypatch, tmp_path, None)
    svc = asyncio.run(run(7))
    assert svc.tick == 11 and svc.failure.endswith("a restart would resume from tick 4 and lose 7 ticks")


# -- moving to a key ----------------------------------------------------------------------

def test_an_unkeyed_directory_moves_to_a_key_with_sim_resume_key(tmp_path, capsys):
    old, new, key = tmp_path / "old", tmp_path / "new", tmp_path / "key"
    key.write_bytes(os.urandom(32))
    key.chmod(0o600)
    assert main(["sim", "--ticks", "6", "--checkpoint", str(old)]) == 0
    assert main(["sim", "--resume", str(old), "--checkpoint-key", str(key), "--ticks", "0", "--checkpoint", str(old)]) == 2
    assert "written without a checkpoint key" in capsys.readouterr().err
    assert main(["sim", "--resume", str(old), "--resume-key", "none", "--checkpoint", str(old), "--checkpoint-key", str(key),
                 "--ticks", "0"]) == 2
    assert "write the rekeyed run to a new directory" in capsys.readouterr().err
    assert main(["sim", "--resume", str(old), "--resume-key", "none", "--checkpoint", str(new), "--checkpoint-key", str(key),
                 "--ticks", "0"]) == 0
    moved = resume_point(new, SCENE, False, checkpoint.load_key(key))
    assert moved is not None and moved.tick == 6
    assert moved.snapshot["cld"].tobytes() == read_checkpoint(list_checkpoints(old)[0]).snapshot["cld"].tobytes()
    with pytest.raises(CheckpointError, match="were written with a checkpoint key; start with --checkpoint-key"):
        resume_point(new, SCENE, False)
