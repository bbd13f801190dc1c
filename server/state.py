"""The automaton state and its file format.

A state file is an ``.npz`` with ``hum``, ``act``, ``cld`` (uint8 0/1, shape
(nz, ny, nx)), ``density`` (float32, same shape), ``atlas`` (2D uint8/uint16,
see :mod:`flatcloud.proto.atlas`), ``tick`` and ``seed``.  Files are written
atomically: a reader never sees a half-written file.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flatcloud.errors import BadInput
from flatcloud.files import atomic_write
from flatcloud.server.scene import Scene

STATE_KEYS = ("hum", "act", "cld", "density", "atlas", "tick", "seed")


class StateError(BadInput):
    """A state file cannot be used; the message names the file and the problem."""


@dataclass
class CloudState:
    """The three bit fields of Dobashi's automaton at one tick, as bool arrays (nz, ny, nx)."""

    hum: np.ndarray
    act: np.ndarray
    cld: np.ndarray
    tick: int = 0

    @classmethod
    def empty(cls, shape: tuple[int, int, int], tick: int = 0) -> "CloudState":
        return cls(*(np.zeros(shape, dtype=bool) for _ in range(3)), tick=tick)

    def copy(self) -> "CloudState":
        return CloudState(self.hum.copy(), self.act.copy(), self.cld.copy(), self.tick)

    def equals(self, other: "CloudState") -> bool:
        return self.tick == other.tick and all(
            np.array_equal(a, b) for a, b in ((self.hum, other.hum), (self.act, other.act), (self.cld, other.cld))
        )


def save_state(path: str | Path, state: CloudState, density: np.ndarray, atlas: np.ndarray, seed: int) -> None:
    arrays = {
        "hum": state.hum.astype(np.uint8), "act": state.act.astype(np.uint8), "cld": state.cld.astype(np.uint8),
        "density": density.astype(np.float32), "atlas": atlas,
        "tick": np.int64(state.tick), "seed": np.uint64(seed),
    }

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    atomic_write(path, write)


def load_state(path: str | Path, scene: Scene) -> CloudState:
    """Read the automaton bits and tick of a state file, checked against ``scene``'s grid."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in ("hum", "act", "cld", "tick") if k not in npz.files]
            if missing:
                raise StateError(f"{path}: not a flatcloud state file (missing {', '.join(missing)})")
            fields = {k: npz[k] for k in ("hum", "act", "cld")}
            tick = npz["tick"]
    except FileNotFoundError:
        raise StateError(f"{path}: no such state file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        if isinstance(exc, StateError):
            raise
        raise StateError(f"{path}: not a readable .npz state file ({exc})") from None
    for name, a in fields.items():
        if a.shape != scene.shape:
            raise StateError(f"{path}: {name} has shape {a.shape} but the scene grid {list(scene.size)} needs {scene.shape} (nz, ny, nx)")
        if a.dtype.kind not in "biu" or not np.isin(a, (0, 1)).all():
            raise StateError(f"{path}: {name} must hold only 0 and 1")
    if tick.shape != () or tick.dtype.kind not in "iu" or int(tick) < 0:
        raise StateError(f"{path}: tick must be a non-negative integer scalar, got {tick!r}")
    return CloudState(*(fields[k].astype(bool) for k in ("hum", "act", "cld")), tick=int(tick))
