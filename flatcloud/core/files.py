"""File output shared by server and client tools: atomic writes and images via OpenImageIO.

Every writer goes through :func:`atomic_write`, so an interrupted or failed
write leaves the previous file (or none), never a partial one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from flatcloud.core.errors import BadInput

#: Image formats the tools write, by extension: integer formats keep the atlas
#: values as they are, float formats get linear values in [0, 1].
IMAGE_FORMATS = {".png": "int", ".tif": "int", ".tiff": "int", ".exr": "float"}


class OutputError(BadInput):
    """An output path cannot be written; the message names it and why."""


def check_image_path(path: str | Path) -> Path:
    """Refuse an unsupported image extension before any work starts."""
    path = Path(path)
    if path.suffix.lower() not in IMAGE_FORMATS:
        raise OutputError(f"{path}: unsupported image format {path.suffix or '(none)'!r}; use one of {', '.join(IMAGE_FORMATS)}")
    return path


def atomic_write(path: str | Path, write) -> None:
    """Call ``write(tmp_path)``, fsync, then rename over ``path`` and fsync the directory.

    The temporary file keeps ``path``'s extension (format-sniffing writers
    need it) and is removed if ``write`` fails.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)          # mkstemp makes 0600; a written file gets the usual permissions
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_image(path: str | Path, pixels: np.ndarray, max_value: int | None = None) -> None:
    """Write a 2D (H, W) or (H, W, C) array with OpenImageIO.

    Integer formats store uint8/uint16 pixels unchanged.  Float formats (EXR)
    store ``pixels / max_value`` as float32 (linear); float input is written as is.
    """
    import OpenImageIO as oiio

    path = check_image_path(path)
    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if IMAGE_FORMATS[path.suffix.lower()] == "float":
        if pixels.dtype.kind in "ui":
            pixels = pixels.astype(np.float32) / np.float32(max_value or np.iinfo(pixels.dtype).max)
        pixels = pixels.astype(np.float32)
    elif pixels.dtype not in (np.uint8, np.uint16):
        raise OutputError(f"{path}: integer image formats take uint8 or uint16 pixels, got {pixels.dtype}")
    fmt = {np.dtype(np.uint8): "uint8", np.dtype(np.uint16): "uint16", np.dtype(np.float32): "float"}[pixels.dtype]
    h, w, c = pixels.shape

    def write(tmp: str) -> None:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OutputError(f"{path}: OpenImageIO cannot write this format: {oiio.geterror()}")
        try:
            if not out.open(tmp, oiio.ImageSpec(w, h, c, fmt)) or not out.write_image(pixels):
                raise OutputError(f"{path}: OpenImageIO failed: {out.geterror()}")
        finally:
            out.close()

    atomic_write(path, write)


def read_image(path: str | Path) -> np.ndarray:
    """Read an image back as (H, W, C) in its stored pixel type."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OutputError(f"{path}: OpenImageIO cannot read it: {oiio.geterror()}")
    try:
        image = inp.read_image(inp.spec().format)
        if image is None:
            raise OutputError(f"{path}: OpenImageIO cannot read its pixels: {inp.geterror()}")
        return image
    finally:
        inp.close()
