"""Checkpoints: the whole simulation state on disk, written atomically, checked on read.

File layout (``ckpt-<tick>.fcp`` in the checkpoint directory)::

    8 bytes   magic b"FLATCKP1" (plain checksum) or b"FLATCKK1" (keyed)
    32 bytes  BLAKE2b-256 of everything after this field (keyed with the
              checkpoint key for b"FLATCKK1")
    rest      an .npz: the pipeline snapshot (bit-planes, smoothing history,
              spread state, ``meta``), ``scene`` (the scene as TOML-shaped JSON,
              run-time weather changes included), ``base_scene`` (the scene the
              run was started from), ``source``, ``epoch``

The randomness is counter-based, so the tick is the whole "RNG position".
Writing goes through :func:`flatcloud.core.files.atomic_write` (temporary file,
fsync, rename, fsync of the directory).

Reading trusts nothing.  The checksum only tells a damaged file from a whole
one; then every field is validated before it reaches the pipeline: each
member's dtype and size from its .npy header (nothing larger than the scene
needs is ever decompressed), the embedded scene through the scene validator,
the buffer sizes against that scene, the tick (0 <= tick < 2**62, and the one
in the file name), the epoch, the spread-smoothing job (inside the grid and
consistent with the tick), and the padding bits of the bit-planes.  A file
that fails any check is logged ("skipping checkpoint …: why; trying the
previous one") and the previous one is used.

Keyed checksum (``--checkpoint-key FILE``).  Without a key anyone who can
write the directory can make a file that passes the checksum; validation
still keeps such a file from crashing the process, but its contents (the
weather, the tick) are whatever its author chose.  With a key (a file of at
least 16 bytes, readable only by its owner, outside the checkpoint
directory), the checksum is a BLAKE2b MAC: a reader with the key refuses
files written without it or with another key.  It protects against anyone
who can write the checkpoint directory (a shared volume, a restored backup)
but cannot read the key file.  It does not protect against someone who can
read the key (the server's user), nor against replaying an older genuine
checkpoint of the same directory, nor against deleting checkpoints.

One writer per directory: :class:`CheckpointWriter` holds ``flock`` on
``DIR/.lock`` for its life, so a second server or ``sim --checkpoint`` on the
same directory is refused.  Pruning keeps the newest ``KEEP`` checkpoints at
or below the tick just written and never deletes one of a higher tick, so a
run never deletes what it just wrote.  ``sim --checkpoint DIR`` refuses a
directory that already holds checkpoints unless it resumes from it.

Nothing is lost.  Reading checks the size first and streams the checksum, so
a file is never held whole.  A directory whose checkpoints are all invalid is
refused unless the operator asks for a fresh start beside them (``fresh``).
Pruning removes only files that verify under the run's own key, and a file of
another run where a new checkpoint goes is renamed aside, never replaced.  On
a full volume the writer removes its own older checkpoints (all but its
newest) and tries once more; a write that still fails says how many ticks a
restart would lose.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from flatcloud.core.errors import BadInput
from flatcloud.proto import limits
from flatcloud.proto import bitplanes
from flatcloud.server.sim.scene import Effect, Scene, SceneError, scene_from_dict, scene_to_dict
from flatcloud.server.sim.state import MAX_TICK, NpzReader

log = logging.getLogger("flatcloud.server")

MAGIC = b"FLATCKP1"
MAGIC_KEYED = b"FLATCKK1"
KEEP = 3
LOCK_NAME = ".lock"
EPOCH_NAME = "epoch"       # the origin's epoch counter (CheckpointWriter.next_epoch)
_NAME = re.compile(r"^ckpt-(\d{12})\.fcp$")
_U8 = (np.dtype("u1"),)
_I64 = (np.dtype("<i8"),)
#: The most a scene's JSON or its source name may take in a checkpoint.
MAX_SCENE_JSON_BYTES = limits.MAX_SCENE_BYTES
MAX_SOURCE_BYTES = 64 << 10
#: The largest checkpoint any scene within the limits can need: every buffer at its widest, plus slack.
_MAX_PLANE_BYTES = limits.MAX_GRID_CELLS // 8 + 4 * limits.MAX_GRID_SIDE ** 2
MAX_CHECKPOINT_BYTES = ((3 + limits.MAX_SMOOTHING_FRAMES + limits.MAX_SMOOTHING_SPREAD) * _MAX_PLANE_BYTES
                        + 5 * 4 * limits.MAX_GRID_CELLS + (16 << 20))
KEY_MIN_BYTES, KEY_MAX_BYTES = 16, 4096
_KIND = "a checkpoint holds hum, act, cld, the smoothing buffers, meta, scene, source and epoch"


class CheckpointError(BadInput):
    """A checkpoint file is damaged or does not fit; the message says which and why."""


@dataclass
class Checkpoint:
    path: Path
    tick: int
    scene: Scene
    snapshot: dict[str, np.ndarray]
    epoch: int
    base_scene: Scene | None = None   # the scene the run was started from (before run-time changes)


# -- the key ---------------------------------------------------------------------

def load_key(path: str | Path, directory: str | Path | None = None) -> bytes:
    """The MAC key derived from key file ``path``; refused if others can read it or it lies in ``directory``."""
    path = Path(path)
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise CheckpointError(f"{path}: a checkpoint key must be a regular file")
        if st.st_mode & 0o077:
            raise CheckpointError(f"{path}: checkpoint key is readable or writable by others (mode {stat.S_IMODE(st.st_mode):o}); "
                                  f"chmod 600 it")
        if not KEY_MIN_BYTES <= st.st_size <= KEY_MAX_BYTES:
            raise CheckpointError(f"{path}: a checkpoint key holds {KEY_MIN_BYTES}..{KEY_MAX_BYTES} bytes, this one {st.st_size} "
                                  f"(make one with: head -c 32 /dev/urandom > {path.name}; chmod 600 {path.name})")
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint key file") from None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint key: {exc.strerror}") from None
    if directory is not None and Path(directory).resolve() in path.resolve().parents:
        raise CheckpointError(f"{path}: the checkpoint key must be kept outside the checkpoint directory {directory}")
    return hashlib.blake2b(data, digest_size=64, person=b"flatcloud-ckpt").digest()


def _hasher(key: bytes | None):
    """The checkpoint checksum: BLAKE2b-256, keyed with the checkpoint key when there is one."""
    return hashlib.blake2b(digest_size=32, key=key or b"")


def digest_of(payload: bytes, key: bytes | None) -> bytes:
    h = _hasher(key)
    h.update(payload)
    return h.digest()


# -- what a scene's snapshot must hold ----------------------------------------------

def expected_buffers(scene: Scene) -> dict[str, int]:
    """Bytes of each snapshot buffer a pipeline of ``scene`` saves (mirrors ``Pipeline._buffers_to_save``)."""
    plane = scene.nz * scene.ny * bitplanes.words_per_row(scene.nx) * 4
    sizes = {"hum": plane, "act": plane, "cld": plane}
    if scene.wants(Effect.SMOOTHING):
        sm = scene.smoothing
        total = sm.total_weight()
        sizes["ring"] = plane * sm.history
        if sm.spread > 1:
            snap = 2 if total * sm.spread < 1 << 16 else 4
            sums = 2 if total < 1 << 16 else 4
            sizes.update({k: snap * scene.cells for k in ("snap_older", "snap_newer", "snap_fresh")})
            sizes.update({k: sums * scene.cells for k in ("sums_a", "sums_b")})
    return {k: max(v, 4) for k, v in sizes.items()}


_BUFFERS = ("hum", "act", "cld", "ring", "snap_older", "snap_newer", "snap_fresh", "sums_a", "sums_b")
_OTHERS = ("meta", "scene", "base_scene", "source", "epoch")


def _scene_member(npz: NpzReader, member: str, source: str) -> Scene:
    raw = npz.read(member, _U8, max_bytes=MAX_SCENE_JSON_BYTES)
    if raw.ndim != 1:
        npz.fail(member, f"has shape {raw.shape}, expected bytes (1-D)")
    try:
        doc = json.loads(raw.tobytes().decode("utf-8"))
        if not isinstance(doc, dict):
            npz.fail(member, f"is JSON of a {type(doc).__name__}, expected a scene table")
        return scene_from_dict(doc, source)
    except CheckpointError:
        raise
    except SceneError as exc:
        npz.fail(member, f"invalid scene ({exc})")
    except (ValueError, TypeError, AttributeError, RecursionError, OverflowError) as exc:   # JSON, UTF-8, odd shapes
        npz.fail(member, f"not a scene's JSON ({type(exc).__name__}: {exc})"[:400])


def _check_meta(npz: NpzReader, meta: np.ndarray, scene: Scene) -> int:
    tick, growth_active, published, job_start, z_done = (int(x) for x in meta)
    bad = lambda what: npz.fail("meta", what)  # noqa: E731
    if not 0 <= tick < MAX_TICK:
        bad(f"tick {tick} is outside 0..{MAX_TICK - 1}")
    if growth_active not in (0, 1):
        bad(f"growth flag {growth_active} is neither 0 nor 1")
    if not 0 <= published <= tick:
        bad(f"published tick {published} is outside 0..{tick} (the tick)")
    spread = scene.smoothing.spread if scene.wants(Effect.SMOOTHING) else 1
    if job_start == -1:
        if z_done != -1:
            bad(f"no spread job but its progress is {z_done}, not -1")
    elif spread > 1:
        # a job starts at a multiple of spread and ends (becomes -1) on its spread-th tick
        if job_start != tick - tick % spread or tick % spread > spread - 2:
            bad(f"spread job started at tick {job_start}, which does not fit tick {tick} and spread {spread}")
        if not 0 <= z_done <= scene.nz:
            bad(f"spread job's layers done {z_done} is outside the grid's 0..{scene.nz}")
    elif not (0 <= job_start <= tick and 0 <= z_done <= scene.nz):
        bad(f"stale spread job (start {job_start}, layers done {z_done}) is outside the tick and grid")
    return tick


def _check_padding(npz: NpzReader, name: str, data: np.ndarray, scene: Scene) -> None:
    """Bits past nx in each row's last word are 0 (the kernels rely on it)."""
    pad = ~np.uint32(bitplanes.last_word_mask(scene.nx))
    if pad:
        words = data.view("<u4").reshape(-1, bitplanes.words_per_row(scene.nx))
        if (words[:, -1] & pad).any():
            npz.fail(name, f"has bits set past x = {scene.nx} (the padding of each row must be 0)")


#: Checkpoints are hashed this much at a time: reading one never holds the whole file.
_READ_CHUNK = 1 << 20
_HEADER = len(MAGIC) + 32


def _open_checked(path: Path, key: bytes | None) -> tuple[BinaryIO, bool]:
    """``path`` opened, its size, magic and checksum checked (streamed, never read whole); the file and whether it is keyed."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        size = os.fstat(f.fileno()).st_size
        if size > MAX_CHECKPOINT_BYTES:
            raise CheckpointError(f"{path}: {size} bytes, more than any scene within the limits needs ({MAX_CHECKPOINT_BYTES})")
        head = f.read(_HEADER)
        if len(head) < _HEADER or head[:8] not in (MAGIC, MAGIC_KEYED):
            raise CheckpointError(f"{path}: not a flatcloud checkpoint (bad magic)")
        keyed = head[:8] == MAGIC_KEYED
        if keyed and key is None:
            raise CheckpointError(f"{path}: written with a checkpoint key; pass the same --checkpoint-key to read it")
        if not keyed and key is not None:
            raise CheckpointError(f"{path}: written without a checkpoint key, refused because a key was given")
        digest = _hasher(key)
        while chunk := f.read(_READ_CHUNK):
            digest.update(chunk)
        if not hmac.compare_digest(digest.digest(), head[8:]):
            raise CheckpointError(f"{path}: checksum mismatch ({'wrong key, or ' if keyed else ''}truncated or corrupted)")
    except OSError as exc:
        f.close()
        raise CheckpointError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except BaseException:
        f.close()
        raise
    return f, keyed


def verifies(path: str | Path, key: bytes | None) -> bool:
    """Whether ``path`` is a whole checkpoint of this run's kind (magic and checksum under ``key``): only such files are pruned."""
    try:
        f, _ = _open_checked(Path(path), key)
    except CheckpointError:
        return False
    f.close()
    return True


def read_checkpoint(path: str | Path, key: bytes | None = None) -> Checkpoint:
    """Read and validate one checkpoint; :class:`CheckpointError` says what is wrong.

    The size is checked before anything is read, the checksum is streamed, and the same open file
    is then parsed, so only the buffers its scene needs are ever held."""
    path = Path(path)
    f, _ = _open_checked(path, key)
    with f, NpzReader(f, str(path), CheckpointError, kind=_KIND, offset=_HEADER) as npz:
        unknown = sorted(set(npz.members) - set(_BUFFERS) - set(_OTHERS))
        if unknown:
            npz.fail(unknown[0], "is not a member a checkpoint has")
        raw_source = npz.read("source", _U8, max_bytes=MAX_SOURCE_BYTES)
        try:
            source = raw_source.tobytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            npz.fail("source", f"not UTF-8 ({exc.reason})")
        scene = _scene_member(npz, "scene", source)
        base = _scene_member(npz, "base_scene", source) if "base_scene" in npz else None
        if base is not None and (base.size, base.atlas_bits) != (scene.size, scene.atlas_bits):
            npz.fail("base_scene", f"has grid {list(base.size)} and {base.atlas_bits}-bit atlas, the scene {list(scene.size)} and "
                                   f"{scene.atlas_bits}; run-time changes keep both")
        sizes = expected_buffers(scene)
        present = {k for k in _BUFFERS if k in npz}
        for name in sorted(present - set(sizes)):
            npz.fail(name, "is a buffer this scene's smoothing settings do not use")
        for name in sorted(set(sizes) - present):
            npz.fail(name, f"missing; this scene's smoothing settings need it ({_KIND})")
        for name, nbytes in sizes.items():      # every header before any data
            npz.check(name, _U8, (nbytes,), what="this scene needs")
        meta = npz.read("meta", _I64, (5,))
        tick = _check_meta(npz, meta, scene)
        epoch = npz.scalar_int("epoch", 0, MAX_TICK - 1)
        snapshot = {"meta": meta}
        for name, nbytes in sizes.items():
            snapshot[name] = npz.read(name, _U8, (nbytes,))
            if name in ("hum", "act", "cld", "ring"):
                _check_padding(npz, name, snapshot[name], scene)
    named = _NAME.match(path.name)
    if named and int(named.group(1)) != tick:
        raise CheckpointError(f"{path}: holds tick {tick}, not the tick its name says")
    return Checkpoint(path, tick, scene, snapshot, epoch, base)


def list_checkpoints(directory: str | Path) -> list[Path]:
    """Checkpoint files in ``directory``, newest tick first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [p for p in directory.iterdir() if _NAME.match(p.name)]
    return sorted(found, key=named_tick, reverse=True)


def path_of(directory: Path, tick: int) -> Path:
    """Where the checkpoint of ``tick`` lives (the name :data:`_NAME` reads back)."""
    return directory / f"ckpt-{tick:012d}.fcp"


def named_tick(path: Path) -> int:
    """The tick a checkpoint's file name gives (names from :func:`list_checkpoints` all match)."""
    named = _NAME.match(path.name)
    if named is None:
        raise CheckpointError(f"{path}: not a checkpoint file name (ckpt-TTTTTTTTTTTT.fcp)")
    return int(named.group(1))


def newest_valid(directory: str | Path, key: bytes | None = None, why: list[str] | None = None) -> Checkpoint | None:
    """The newest checkpoint that reads back whole and valid; the others are logged and skipped (their reasons
    appended to ``why``)."""
    for path in list_checkpoints(directory):
        try:
            return read_checkpoint(path, key)
        except CheckpointError as exc:
            log.warning("skipping checkpoint %s: %s; trying the previous one", path.name, exc)
            if why is not None:
                why.append(str(exc))
    return None


def _check_key_kind(directory: str | Path, key: bytes | None) -> None:
    """Refuse to start on checkpoints of the other kind: a run without a key would skip keyed checkpoints and
    start over, and its own checkpoints would then prune them; a keyed run neither reads nor prunes unkeyed ones."""
    kinds: dict[bytes, Path] = {}
    for path in list_checkpoints(directory):
        try:
            with open(path, "rb") as f:
                kinds.setdefault(f.read(8), path)
        except OSError:
            continue                     # unreadable: newest_valid says why when it gets there
    if key is None and MAGIC_KEYED in kinds:
        raise CheckpointError(f"{directory}: its checkpoints ({kinds[MAGIC_KEYED].name} and maybe more) were written with a "
                              "checkpoint key; start with --checkpoint-key and the key file they were written with (without "
                              "it they would be skipped, and this run's checkpoints would prune them)")
    if key is not None and MAGIC in kinds:
        raise CheckpointError(f"{directory}: {kinds[MAGIC].name} (and maybe more) was written without a checkpoint key, and "
                              "a run with --checkpoint-key neither reads nor prunes such files; move the unkeyed checkpoints "
                              f"out of {directory}, or start without the key")


def same_scene(a: Scene, b: Scene) -> bool:
    """Equal contents; the source name does not count."""
    return scene_to_dict(a) == scene_to_dict(b)


#: How a server starts over beside checkpoints that are all invalid (``sim`` says its own).
FRESH_HINT = "or pass --fresh to start over at tick 0 beside them"


def resume_point(directory: str | Path, scene: Scene, scene_was_given: bool, key: bytes | None = None,
                 fresh: bool = False, hint: str = FRESH_HINT) -> Checkpoint | None:
    """The checkpoint to resume from, or None to start fresh (``directory`` holds no checkpoint).

    A scene the user gave must be the one the run started from (or its current weather); a
    directory whose checkpoints are all invalid is refused unless ``fresh`` (the operator's
    ``--fresh``) says to start over beside them.  Otherwise :class:`CheckpointError` says how
    to resume or start fresh.
    """
    _check_key_kind(directory, key)
    why: list[str] = []
    found = newest_valid(directory, key, why)
    if found is not None and fresh:
        raise CheckpointError(f"{directory}: --fresh, but {found.path.name} (tick {found.tick}) is a valid checkpoint; to resume it, "
                              "omit --fresh; to start over, use another checkpoint directory")
    if found is None:
        if why and not fresh:
            raise CheckpointError(f"{directory}: none of its {len(why)} checkpoint(s) can be resumed (newest: {why[0]}); "
                                  f"fix or move them, {hint} (files that cannot be verified are never pruned)")
        return None
    if not scene_was_given:
        return found
    base = found.base_scene or found.scene
    if not (same_scene(scene, base) or same_scene(scene, found.scene)):
        raise CheckpointError(
            f"{directory}: its checkpoints ({found.path.name}, tick {found.tick}) were written for another scene than {scene.source}; "
            f"to resume, omit the scene or pass the one they were written for ({base.source}); to start fresh, "
            f"use another checkpoint directory or remove the checkpoints in {directory}")
    return found


# -- writing ---------------------------------------------------------------------------
