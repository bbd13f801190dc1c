"""Checkpoints: the whole simulation state on disk, written atomically, checked on read.

File layout (``ckpt-<tick>.fcp`` in the checkpoint directory)::

    8 bytes   magic b"FLATCKP1"
    32 bytes  BLAKE2b-256 of everything after this field
    rest      an .npz: the pipeline snapshot (bit-planes, smoothing history,
              spread state, tick), ``scene`` (the scene as TOML-shaped JSON,
              run-time weather changes included), ``seed``, ``epoch``

The randomness is counter-based, so the tick is the whole "RNG position".
Writing goes through :func:`flatcloud.files.atomic_write` (temporary file,
fsync, rename, fsync of the directory); the newest ``KEEP`` checkpoints are
kept.  Reading verifies the checksum and falls back to older checkpoints,
logging why.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flatcloud.errors import BadInput
from flatcloud.files import atomic_write
from flatcloud.server.scene import Scene, SceneError, scene_from_dict, scene_to_dict

log = logging.getLogger("flatcloud.server")

MAGIC = b"FLATCKP1"
KEEP = 3
_NAME = re.compile(r"^ckpt-(\d{12})\.fcp$")


class CheckpointError(BadInput):
    """A checkpoint file is damaged or does not fit; the message says which and why."""


@dataclass
class Checkpoint:
    path: Path
    tick: int
    scene: Scene
    snapshot: dict[str, np.ndarray]
    epoch: int


def write_checkpoint(directory: str | Path, pipeline, epoch: int = 0, keep: int = KEEP) -> Path:
    directory = Path(directory)
    snap = pipeline.snapshot()
    tick = int(snap["meta"][0])
    arrays = dict(snap, scene=np.frombuffer(json.dumps(scene_to_dict(pipeline.scene)).encode(), np.uint8),
                  source=np.frombuffer(pipeline.scene.source.encode(), np.uint8), epoch=np.int64(epoch))
    body = io.BytesIO()
    np.savez(body, **arrays)
    payload = body.getvalue()
    path = directory / f"ckpt-{tick:012d}.fcp"

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(MAGIC + hashlib.blake2b(payload, digest_size=32).digest() + payload)

    atomic_write(path, write)
    for old in list_checkpoints(directory)[keep:]:
        old.unlink(missing_ok=True)
    return path


def list_checkpoints(directory: str | Path) -> list[Path]:
    """Checkpoint files in ``directory``, newest tick first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [p for p in directory.iterdir() if _NAME.match(p.name)]
    return sorted(found, key=lambda p: int(_NAME.match(p.name).group(1)), reverse=True)


def read_checkpoint(path: Path) -> Checkpoint:
    data = path.read_bytes()
    if len(data) < 40 or data[:8] != MAGIC:
        raise CheckpointError(f"{path}: not a flatcloud checkpoint (bad magic)")
    digest, payload = data[8:40], data[40:]
    if hashlib.blake2b(payload, digest_size=32).digest() != digest:
        raise CheckpointError(f"{path}: checksum mismatch (truncated or corrupted)")
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        doc = json.loads(arrays.pop("scene").tobytes())
        source = arrays.pop("source").tobytes().decode()
        scene = scene_from_dict(doc, source)
    except (ValueError, KeyError, zipfile.BadZipFile, SceneError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable contents ({exc})") from None
    epoch = int(arrays.pop("epoch"))
    return Checkpoint(path, int(arrays["meta"][0]), scene, arrays, epoch)


def newest_valid(directory: str | Path) -> Checkpoint | None:
    """The newest checkpoint that reads back whole; damaged newer ones are logged and skipped."""
    for path in list_checkpoints(directory):
        try:
            return read_checkpoint(path)
        except (CheckpointError, OSError) as exc:
            log.warning("skipping checkpoint %s: %s; trying the previous one", path.name, exc)
    return None
