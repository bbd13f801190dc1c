"""The GL plumbing the renderer stands on: the headless context, checked view sizes, uniforms, read-backs."""

from __future__ import annotations

import moderngl
import numpy as np

from flatcloud.client.lighting import SettingsError

GL_REQUIRE = 430
#: Largest render target a frame may ask for (per side).
MAX_IMAGE_SIDE = 8192
MAX_SLICES = 4096


def check_view(size: tuple[int, int], slices: int) -> None:
    w, h = size
    if not (1 <= w <= MAX_IMAGE_SIDE and 1 <= h <= MAX_IMAGE_SIDE):
        raise SettingsError(f"image size {w}x{h} outside 1..{MAX_IMAGE_SIDE} per side")
    if not 1 <= slices <= MAX_SLICES:
        raise SettingsError(f"slice count {slices} outside 1..{MAX_SLICES}")


def create_headless_context() -> moderngl.Context:
    """An OpenGL 4.3+ context without a window (EGL)."""
    # moderngl's stub annotates **settings as Dict[str, Any], typing every keyword as a dict; backend is a name
    return moderngl.create_context(standalone=True, backend="egl", require=GL_REQUIRE)  # type: ignore[arg-type]


def set_uniform(program, name: str, value) -> None:
    """Set a uniform if the compiled program kept it (unused uniforms are optimised away)."""
    member = program.get(name, None)        # not ``name in program``: that walks every member (2 ms a light pass)
    if member is not None:
        member.value = value


def composited(pixels: bytes, size: tuple[int, int], background) -> np.ndarray:
    """A read-back RGBA float32 target (rows bottom-up) as an image (H, W, 4), row 0 at the top, its
    premultiplied colour over ``background``: rgb + (1 - alpha)·background, alpha kept.  Contiguous
    passes over all four channels, the background's alpha 0 (a + (1 - a)·0 = a), rather than a strided
    update of rgb: the same float32 operations and bits in 2.7 ms instead of 7.0 at 512² here."""
    h, w = size
    src = np.frombuffer(pixels, dtype="f4").reshape(h, w, 4)[::-1]
    bg = np.asarray(tuple(background) + (0.0,), dtype="f4")
    if not bg.any():
        return src.copy()                       # + (1 - a)·0 changes nothing
    image = np.multiply(np.float32(1.0) - src[..., 3:4], bg)
    image += src
    return image
