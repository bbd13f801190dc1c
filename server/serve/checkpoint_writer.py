"""Writing checkpoints: atomic files, pruning to the newest verifiable ones, the lock, the epoch counter, a full disk.

The file format and reading are :mod:`flatcloud.server.serve.checkpoint`'s; see its docstring."""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import re
import time
from pathlib import Path

import numpy as np

from flatcloud.core.files import atomic_write
from flatcloud.server.serve.checkpoint import (
    EPOCH_NAME, FRESH_HINT, KEEP, LOCK_NAME, MAGIC, MAGIC_KEYED, Checkpoint, CheckpointError, digest_of, list_checkpoints,
    named_tick, path_of, resume_point, verifies,
)
from flatcloud.server.sim.scene import Scene, scene_to_dict
from flatcloud.server.sim.state import MAX_TICK

log = logging.getLogger("flatcloud.server")


def _encode(pipeline, epoch: int, base_scene: Scene | None, key: bytes | None) -> tuple[int, bytes]:
    import io

    snap = pipeline.snapshot()
    tick = int(snap["meta"][0])
    as_bytes = lambda text: np.frombuffer(text.encode(), np.uint8)  # noqa: E731
    arrays = dict(snap, scene=as_bytes(json.dumps(scene_to_dict(pipeline.scene))),
                  base_scene=as_bytes(json.dumps(scene_to_dict(base_scene or pipeline.scene))),
                  source=as_bytes(pipeline.scene.source), epoch=np.int64(epoch))
    body = io.BytesIO()
    np.savez(body, **arrays)
    payload = body.getvalue()
    return tick, (MAGIC_KEYED if key else MAGIC) + digest_of(payload, key) + payload


def _prune(directory: Path, tick: int, keep: int, key: bytes | None) -> None:
    """Keep the newest ``keep`` checkpoints at or below ``tick``; never touch a newer one, nor one that does not
    verify under ``key`` (another run's, a damaged one: evidence the operator decides about)."""
    older = [p for p in list_checkpoints(directory) if named_tick(p) <= tick]
    for old in older[keep:]:
        if not verifies(old, key):
            log.warning("not pruning checkpoint %s: it does not verify %s; move or remove it by hand", old.name,
                        "under this run's key" if key else "(a keyed or damaged file)")
            continue
        _unlink(old)


def _unlink(path: Path) -> bool:
    try:
        path.unlink(missing_ok=True)
        return True
    except OSError as exc:
        log.warning("cannot prune checkpoint %s: %s", path, exc.strerror)
        return False


def _write_file(path: Path, data: bytes) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(data)
    atomic_write(path, write)


def write_checkpoint(directory: str | Path, pipeline, epoch: int = 0, keep: int = KEEP, *,
                     key: bytes | None = None, base_scene: Scene | None = None) -> Path:
    """Write ``pipeline``'s state to ``directory`` atomically; :class:`CheckpointError` if it cannot
    be written (no partial file is left).  Prefer :class:`CheckpointWriter`, which also locks and
    makes room on a full volume."""
    directory = Path(directory)
    tick, data = _encode(pipeline, epoch, base_scene, key)
    path = path_of(directory, tick)
    try:
        _write_file(path, data)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot write checkpoint: {exc.strerror or exc}") from exc
    _prune(directory, tick, keep, key)
    return path


#: The errors of a volume (or quota) that is full: room can be made by removing older checkpoints.
_FULL = (errno.ENOSPC, errno.EDQUOT)


#: atomic_write's temporary name for ckpt-TTTTTTTTTTTT.fcp: .ckpt-TTTTTTTTTTTT.<random>.tmp.fcp
_TEMP_NAME = re.compile(r"^\.ckpt-\d{12}\..+\.tmp\.fcp$")


class CheckpointWriter:
    """A checkpoint directory opened for writing: holds ``DIR/.lock`` (flock) until :meth:`close`."""

    def __init__(self, directory: str | Path, key: bytes | None = None, keep: int = KEEP) -> None:
        self.directory, self.key, self.keep = Path(directory), key, keep
        self.base_scene: Scene | None = None
        self.written: list[Path] = []          # this run's checkpoints still on disk, oldest first
        self.saved_tick: int | None = None     # the newest tick on disk for this run (written or resumed from)
        self.resumed: Path | None = None       # the checkpoint this run resumed from
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(self.directory / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except FileExistsError:
            raise CheckpointError(f"{self.directory}: exists and is not a directory; --checkpoint takes a directory") from None
        except OSError as exc:
            raise CheckpointError(f"{self.directory}: cannot use as a checkpoint directory: {exc.strerror or exc}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip()
            os.close(self._fd)
            self._fd = None
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise CheckpointError(f"{self.directory}: another process{f' (pid {holder})' if holder.isdigit() else ''} holds "
                                      f"{LOCK_NAME} and writes checkpoints there; one server or sim per checkpoint directory") from None
            raise CheckpointError(f"{self.directory}: cannot lock {LOCK_NAME}: {exc.strerror}") from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)
        self._remove_stale_temporaries()

    def _remove_stale_temporaries(self) -> None:
        """Temporary files a killed writer left (SIGKILL mid-write): with the lock held no write of ours is in flight."""
        stale = [p for p in self.directory.iterdir() if _TEMP_NAME.match(p.name)]
        for path in stale:
            try:
                path.unlink()
            except OSError as exc:
                log.warning("cannot remove stale temporary checkpoint %s: %s", path.name, exc.strerror)
        if stale:
            log.info("removed %d temporary checkpoint file(s) a killed run left in %s", len(stale), self.directory)

    def resume_point(self, scene: Scene, scene_was_given: bool, fresh: bool = False, hint: str = FRESH_HINT) -> Checkpoint | None:
        """:func:`resume_point` under this writer's lock; later checkpoints carry the resumed run's base scene."""
        found = resume_point(self.directory, scene, scene_was_given, self.key, fresh, hint)
        self.base_scene = (found.base_scene or found.scene) if found else scene
        if found is not None:
            self.saved_tick, self.resumed = found.tick, found.path
        return found

    def start_fresh(self, scene: Scene) -> None:
        """Refuse a directory that holds checkpoints (of another run): a fresh run would mix with them."""
        existing = list_checkpoints(self.directory)
        if existing:
            raise CheckpointError(f"{self.directory}: already holds checkpoints (newest {existing[0].name}); to continue them, "
                                  f"resume from this directory; to start fresh, use another directory or remove them")
        self.base_scene = scene

    def write(self, pipeline, epoch: int = 0) -> Path:
        """Write a checkpoint of ``pipeline``, then prune.  On a full volume, this run's own older checkpoints
        (all but its newest) make room and the write is tried once more.  A failure raises
        :class:`CheckpointError` saying how many ticks a restart would lose."""
        if self._fd is None:
            raise CheckpointError(f"{self.directory}: checkpoint writer is closed")
        tick, data = _encode(pipeline, epoch, self.base_scene, self.key)
        path = path_of(self.directory, tick)
        try:
            self._keep_foreign(path)
            try:
                _write_file(path, data)
            except OSError as exc:
                if exc.errno not in _FULL or not self._make_room(path):
                    raise
                _write_file(path, data)
        except OSError as exc:
            raise CheckpointError(f"{path}: cannot write checkpoint: {exc.strerror or exc}; {self.lost(tick)}") from exc
        self.written = [p for p in self.written if p != path] + [path]
        self.saved_tick = tick
        _prune(self.directory, tick, self.keep, self.key)
        self.written = [p for p in self.written if p.exists()]
        return path

    def next_epoch(self, clock_epoch: int, resumed: Checkpoint | None) -> int:
        """This start's epoch: one more than any before it in this directory, kept in ``DIR/epoch`` before it is used.

        Epochs order an origin's restarts for relays (server/fanout/signing.py), so they must grow even when the clock
        steps back: the counter file wins over the clock once it exists.  A first start takes ``clock_epoch``."""
        path = self.directory / EPOCH_NAME
        try:
            text = path.read_text()[:64].strip() if path.exists() else None
        except (OSError, UnicodeDecodeError) as exc:
            raise CheckpointError(f"{path}: cannot read the epoch counter: {getattr(exc, 'strerror', None) or exc}") from None
        if text is not None and not (text.isdigit() and int(text) < MAX_TICK - 1):
            raise CheckpointError(f"{path}: the epoch counter holds {text[:20]!r}, not an integer in 0..{MAX_TICK - 2}; "
                                  "restore it, or remove it to count from the clock again")
        epoch = int(text) + 1 if text is not None else clock_epoch
        if resumed is not None:
            epoch = max(epoch, resumed.epoch + 1)
        try:
            atomic_write(path, lambda tmp: Path(tmp).write_text(f"{epoch}\n"))
        except OSError as exc:
            raise CheckpointError(f"{path}: cannot keep the epoch counter ({exc.strerror or exc}); a restart could "
                                  "reuse this epoch") from None
        return epoch

    def _keep_foreign(self, path: Path) -> None:
        """A file of another run where this checkpoint goes (``--fresh`` beside invalid ones) is renamed aside, not replaced."""
        if path.exists() and path not in self.written and path != self.resumed:
            kept = path.with_name(f"{path.name}.kept-{time.time_ns()}")
            os.rename(path, kept)
            log.warning("%s was not written by this run: kept as %s, and this run's checkpoint takes its name", path.name, kept.name)

    def lost(self, tick: int) -> str:
        """What a restart now would lose, for messages: the ticks since the newest checkpoint on disk."""
        if self.saved_tick is None:
            return f"no checkpoint of this run is on disk: a restart would lose all {tick} ticks"
        return f"a restart would resume from tick {self.saved_tick} and lose {tick - self.saved_tick} ticks"

    def _make_room(self, path: Path) -> int:
        """Remove this run's own checkpoints but its newest (never another's); how many were removed."""
        mine = [p for p in self.written if p != path][:-1]
        removed = sum(_unlink(p) for p in mine)
        self.written = [p for p in self.written if p.exists()]
        if removed:
            log.warning("%s is full: removed %d of this run's older checkpoints to make room, trying again", self.directory, removed)
        return removed

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)          # releases the lock
            self._fd = None

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            self.close()

    def __enter__(self) -> "CheckpointWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
