"""The automaton state and its file format.

A state file is an ``.npz`` with ``hum``, ``act``, ``cld`` (uint8 0/1, shape
(nz, ny, nx)), ``density`` (float32, same shape), ``atlas`` (2D uint8/uint16,
see :mod:`flatcloud.proto.atlas`), ``tick`` and ``seed``.  Files are written
atomically: a reader never sees a half-written file.

Reading trusts nothing in the file.  :class:`NpzReader` looks at the zip
directory and at each member's ``.npy`` header (shape, dtype) before a byte
of array data is decompressed, so a zip bomb, a header claiming terabytes, an
object array or a truncated member is refused from its headers, and a member
is only ever read up to the size its checked header declares.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, NoReturn

import numpy as np
from numpy.lib import format as npy_format

from flatcloud.core.errors import BadInput
from flatcloud.core.files import atomic_write
from flatcloud.proto import limits
from flatcloud.server.sim.scene import Scene

STATE_KEYS = ("hum", "act", "cld", "density", "atlas", "tick", "seed")

#: Ticks are int64 on disk and on the wire; this bound leaves room to add to them.
MAX_TICK = 1 << 62
#: Members a state file or checkpoint may hold at most (the zip directory is read whole).
MAX_MEMBERS = 64

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
#: Bit-field dtypes a state file may use (numpy writes uint8; bool and other integers read the same).
BIT_DTYPES = tuple(np.dtype(t) for t in ("?", "u1", "i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8"))
INT_SCALAR_DTYPES = tuple(np.dtype(t) for t in ("u1", "i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8"))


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
        return cls(np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool), tick=tick)

    def copy(self) -> "CloudState":
        return CloudState(self.hum.copy(), self.act.copy(), self.cld.copy(), self.tick)

    def equals(self, other: "CloudState") -> bool:
        return self.tick == other.tick and all(
            np.array_equal(a, b) for a, b in ((self.hum, other.hum), (self.act, other.act), (self.cld, other.cld))
        )


def save_state(path: str | Path, state: CloudState, density: np.ndarray, atlas: np.ndarray, seed: int) -> None:
    arrays: dict[str, np.ndarray | np.generic] = {
        "hum": state.hum.astype(np.uint8), "act": state.act.astype(np.uint8), "cld": state.cld.astype(np.uint8),
        "density": density.astype(np.float32), "atlas": atlas,
        "tick": np.int64(state.tick), "seed": np.uint64(seed),
    }

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, allow_pickle=False, **arrays)   # numbers only (and the stub then takes **arrays)

    atomic_write(path, write)


def _size(nbytes: int) -> str:
    for unit, scale in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{nbytes} bytes"


@dataclass(frozen=True)
class Header:
    """A member's ``.npy`` header, read without touching its data."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool
    nbytes: int


class NpzReader:
    """An ``.npz`` read member by member, every size checked from the headers first.

    ``source`` is a path or the bytes of an npz; ``name`` labels every error
    (``"<name>: <member>: <problem>"``); ``error`` is the exception class raised.
    """

    def __init__(self, source: str | Path | bytes | IO[bytes], name: str, error: type[Exception] = StateError,
                 max_file_bytes: int | None = None, kind: str = "a state file is an .npz with hum, act, cld, density, atlas, tick and seed",
                 offset: int = 0) -> None:
        self.name, self.error, self.kind = name, error, kind
        try:
            if isinstance(source, (bytes, bytearray, memoryview)):
                fileobj: IO[bytes] = io.BytesIO(source)
                size = len(source)
            elif hasattr(source, "read"):          # an open binary file; the npz starts at ``offset`` (zip allows a prefix)
                fileobj = source                    # type: ignore[assignment]
                size = os.fstat(fileobj.fileno()).st_size
            else:
                fileobj = open(source, "rb")
                size = Path(source).stat().st_size
        except FileNotFoundError:
            raise error(f"{name}: no such file") from None
        except IsADirectoryError:
            raise error(f"{name}: is a directory, not a file") from None
        except OSError as exc:
            raise error(f"{name}: cannot read: {exc.strerror or exc}") from None
        self._file = fileobj
        try:
            if max_file_bytes is not None and size > max_file_bytes:
                self.fail(None, f"file is {_size(size)}, more than the {_size(max_file_bytes)} it can need")
            fileobj.seek(offset)
            start = fileobj.read(8)
            fileobj.seek(0)
            if start.startswith(_NPY_MAGIC):
                self.fail(None, f"this is a plain .npy array; {kind}")
            if not start.startswith(_ZIP_MAGICS):
                self.fail(None, f"not a readable .npz (no zip signature); {kind}")
            self.zip = zipfile.ZipFile(fileobj)
            infos = self.zip.infolist()
        except self.error:
            self.close()
            raise
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, NotImplementedError) as exc:
            self.close()
            raise error(f"{name}: not a readable .npz ({exc})") from None
        if len(infos) > MAX_MEMBERS:
            self.close()
            self.fail(None, f"holds {len(infos)} members, more than the {MAX_MEMBERS} allowed")
        self.members: dict[str, zipfile.ZipInfo] = {}
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if key in self.members:
                self.close()
                self.fail(key, "appears twice in the zip directory")
            self.members[key] = info
        self._headers: dict[str, tuple[Header, int]] = {}

    def fail(self, member: str | None, problem: str) -> NoReturn:
        where = f"{self.name}: {member}" if member is not None else self.name
        raise self.error(f"{where}: {problem}")

    def close(self) -> None:
        if getattr(self, "zip", None) is not None:
            self.zip.close()
        self._file.close()

    def __enter__(self) -> "NpzReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __contains__(self, member: str) -> bool:
        return member in self.members

    def header(self, member: str) -> Header:
        """Shape and dtype of ``member`` from its .npy header; nothing of its data is read."""
        if member in self._headers:
            return self._headers[member][0]
        info = self.members.get(member)
        if info is None:
            self.fail(member, f"missing; {self.kind}")
        if not info.filename.endswith(".npy"):
            self.fail(member, "is not an .npy member")
        if info.flag_bits & 0x1:
            self.fail(member, "is encrypted")
        try:
            with self.zip.open(info) as f:
                version = npy_format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = npy_format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = npy_format.read_array_header_2_0(f)
                else:
                    self.fail(member, f".npy format version {version} is not supported")
                offset = f.tell()
        except self.error:
            raise
        except (ValueError, zipfile.BadZipFile, OSError, EOFError, NotImplementedError, RuntimeError, SyntaxError) as exc:
            self.fail(member, f"unreadable .npy header ({exc})")
        if dtype.hasobject:
            self.fail(member, "holds Python objects; only plain numeric arrays are read (pickles never are)")
        if any(not isinstance(n, int) or n < 0 for n in shape):
            self.fail(member, f"header declares an invalid shape {shape}")
        nbytes = math.prod(shape) * dtype.itemsize
        if info.file_size != offset + nbytes:
            self.fail(member, f"header declares shape {shape} of {dtype} ({_size(nbytes)}) but the member holds "
                              f"{_size(max(0, info.file_size - offset))} of data (truncated or padded)")
        head = Header(tuple(shape), dtype, bool(fortran), nbytes)
        self._headers[member] = (head, offset)
        return head

    def check(self, member: str, dtypes: tuple[np.dtype, ...], shape: tuple[int, ...] | None = None,
              max_bytes: int | None = None, what: str = "") -> Header:
        """The header of ``member``, refused unless its dtype is one of ``dtypes``, its
        shape is ``shape`` (when given) and its data fits ``max_bytes`` (when given)."""
        head = self.header(member)
        if head.dtype not in dtypes:
            names = ", ".join(sorted({str(d) for d in dtypes}))
            self.fail(member, f"has dtype {head.dtype.str}, expected {names}")
        if shape is not None and head.shape != tuple(shape):
            self.fail(member, f"has shape {head.shape} ({_size(head.nbytes)}), {what or 'expected'} {tuple(shape)}")
        if max_bytes is not None and head.nbytes > max_bytes:
            self.fail(member, f"header declares shape {head.shape} ({_size(head.nbytes)}), more than the {_size(max_bytes)} allowed")
        return head

    def read(self, member: str, dtypes: tuple[np.dtype, ...], shape: tuple[int, ...] | None = None,
             max_bytes: int | None = None, what: str = "") -> np.ndarray:
        """The array ``member`` after :meth:`check`; exactly its declared bytes are decompressed."""
        head = self.check(member, dtypes, shape, max_bytes, what)
        offset = self._headers[member][1]
        try:
            with self.zip.open(self.members[member]) as f:
                f.read(offset)
                data = f.read(head.nbytes)
                rest = f.read(1)             # reaches the end: the zip's CRC-32 is checked
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, RuntimeError) as exc:
            self.fail(member, f"unreadable data ({exc})")
        if len(data) != head.nbytes or rest:
            self.fail(member, f"holds {len(data)} bytes of data, its header declares {head.nbytes}")
        return np.frombuffer(data, head.dtype).reshape(head.shape, order="F" if head.fortran else "C")

    def scalar_int(self, member: str, minimum: int = 0, maximum: int = MAX_TICK - 1) -> int:
        value = int(self.read(member, INT_SCALAR_DTYPES, (), what="expected a scalar"))
        if not minimum <= value <= maximum:
            self.fail(member, f"{value} is outside {minimum}..{maximum}")
        return value


def state_file_limit(cells: int, atlas_bytes: int) -> int:
    """The most bytes a state file of a grid can take: every member as wide as allowed, plus headers."""
    return 3 * 8 * cells + 4 * cells + atlas_bytes + (1 << 20)


def load_state(path: str | Path, scene: Scene) -> CloudState:
    """Read the automaton bits and tick of a state file, checked against ``scene``'s grid."""
    path = Path(path)
    layout = scene.layout
    limit = state_file_limit(scene.cells, layout.shape[0] * layout.shape[1] * 2)
    with NpzReader(path, str(path), max_file_bytes=limit) as npz:
        need = f"the scene grid {list(scene.size)} needs (nz, ny, nx) ="
        for name in ("hum", "act", "cld"):          # every header first: nothing is read from a file that cannot fit
            npz.check(name, BIT_DTYPES, scene.shape, what=need)
        tick = npz.scalar_int("tick")
        fields = {}
        for name in ("hum", "act", "cld"):
            a = npz.read(name, BIT_DTYPES, scene.shape, what=need)
            if not np.isin(a, (0, 1)).all():
                npz.fail(name, "must hold only 0 and 1")
            fields[name] = a.astype(bool)
    return CloudState(fields["hum"], fields["act"], fields["cld"], tick=tick)


def load_state_atlas(path: str | Path):
    """The atlas of a state file with its layout and tick (``None`` if it has none): what ``render`` draws.

    The volume shape comes from the ``density`` (or ``cld``) header; only the atlas is read.
    """
    from flatcloud.proto.atlas import AtlasLayout

    path = Path(path)
    limit = state_file_limit(limits.MAX_GRID_CELLS, limits.MAX_ATLAS_BYTES)
    with NpzReader(path, str(path), max_file_bytes=limit) as npz:
        volume = "density" if "density" in npz else "cld"
        shape = npz.header(volume).shape
        if len(shape) != 3:
            npz.fail(volume, f"has shape {shape}; a volume is 3-D (nz, ny, nx)")
        if min(shape) < 1 or max(shape) > limits.MAX_GRID_SIDE or math.prod(shape) > limits.MAX_GRID_CELLS:
            npz.fail(volume, f"shape {shape} is outside the grid limits (sides 1..{limits.MAX_GRID_SIDE}, "
                             f"at most {limits.MAX_GRID_CELLS} cells)")
        nz, ny, nx = shape
        head = npz.check("atlas", (np.dtype("u1"), np.dtype("<u2")))
        layout = AtlasLayout(nx, ny, nz, 8 if head.dtype == np.uint8 else 16)
        atlas = npz.read("atlas", (head.dtype,), layout.shape, what=f"its {nx}x{ny}x{nz} volume needs")
        tick = npz.scalar_int("tick") if "tick" in npz else None
    return layout, atlas, tick
