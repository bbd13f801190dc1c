"""A viewer's output files: frames (sRGB 8-bit PNG/TIFF or linear float EXR), time-lapses (animated WebP) and the lit volume
(.npz)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flatcloud.core.files import atomic_write, write_image


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    c = np.clip(linear, 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return (s * 255 + 0.5).astype(np.uint8)


def save_frame(path: Path, image: np.ndarray) -> None:
    if path.suffix.lower() == ".exr":
        write_image(path, image.astype(np.float32))
    else:
        write_image(path, to_srgb8(image[..., :3]))


def save_lit(path: str, lit: np.ndarray, tick: int | None) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, lit=lit.astype(np.float32), tick=np.int64(-1 if tick is None else tick))

    atomic_write(path, write)


class Timelapse:
    """Frames collected for a time-lapse, written atomically by :meth:`write` at ``fps`` frames a second: an animated
    WebP that loops (Pillow), or an H.264 MP4 (PyAV, the 'video' extra).  The frames are the images ``save_frame``
    would write (linear RGB, shown as sRGB 8-bit)."""

    SUFFIXES = (".webp", ".mp4")

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path, self.fps = Path(path), fps
        self.frames: list[np.ndarray] = []

    @property
    def mp4(self) -> bool:
        return self.path.suffix.lower() == ".mp4"

    def add(self, image: np.ndarray) -> None:
        self.frames.append(to_srgb8(image[..., :3]))

    def write(self) -> None:
        if not self.frames:
            raise ValueError("a time-lapse of no frame")
        atomic_write(self.path, self._mp4 if self.mp4 else self._webp)

    def _webp(self, tmp: str) -> None:
        from PIL import Image

        images = [Image.fromarray(f, "RGB") for f in self.frames]
        images[0].save(tmp, format="WEBP", save_all=True, append_images=images[1:], duration=round(1000 / self.fps), loop=0,
                       quality=90, method=4)

    def _mp4(self, tmp: str) -> None:
        from fractions import Fraction

        import av

        h, w = self.frames[0].shape[:2]
        with av.open(tmp, mode="w", format="mp4") as out:
            stream = out.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1001))
            stream.width, stream.height = w + w % 2, h + h % 2       # 4:2:0 wants even sides: the last row/column repeated
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": "18"}
            for f in self.frames:
                even = np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(even), format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
