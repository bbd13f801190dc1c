"""Pinhole camera in volume coordinates (the box [0, nx] × [0, ny] × [0, nz], z up).

The GL view pass and the CPU reference both get their rays from here: pixel
(px, py), row 0 at the top, looks through its centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flatcloud.client.lighting import SettingsError


#: Cameras by name (``--camera NAME``, the page's ``#camera=NAME``; the page keeps a generated copy): the eye and the
#: target as fractions of the grid's sides (x, y, z), and the vertical field of view in degrees.  ``ground``: at the
#: grid's south edge, near the ground, looking across it toward the horizon and up into the clouds; ``flight``: above
#: the cloud deck, south of it, looking ahead and down.
Fractions = tuple[float, float, float]
CAMERA_PRESETS: dict[str, tuple[Fractions, Fractions, float]] = {
    "ground": ((0.5, -0.1, 0.03), (0.5, 0.8, 0.6), 60.0), "flight": ((0.5, -0.25, 2.5), (0.5, 0.6, 0.3), 55.0)}


@dataclass(frozen=True)
class Camera:
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_y: float = 45.0          # degrees
    near: float = 0.05
    far: float = 10000.0

    def __post_init__(self) -> None:
        e, t = np.asarray(self.eye, float), np.asarray(self.target, float)
        if e.shape != (3,) or t.shape != (3,) or not (np.all(np.isfinite(e)) and np.all(np.isfinite(t))):
            raise SettingsError(f"camera eye and target must be 3 finite numbers each, got {self.eye} and {self.target}")
        if np.linalg.norm(t - e) == 0:
            raise SettingsError("camera eye and target coincide")
        if np.linalg.norm(np.cross(t - e, np.asarray(self.up, float))) < 1e-9 * np.linalg.norm(t - e):
            raise SettingsError("camera looks along its up vector; pick another target or up")
        if not 1 <= self.fov_y <= 170:
            raise SettingsError(f"field of view must be 1..170 degrees, got {self.fov_y}")
        if not 0 < self.near < self.far:
            raise SettingsError(f"need 0 < near < far, got {self.near}, {self.far}")

    @classmethod
    def orbit(cls, center, distance: float, azimuth: float, elevation: float, fov_y: float = 45.0) -> "Camera":
        """Looking at ``center`` from ``distance`` at azimuth/elevation in degrees (azimuth 0: from +x)."""
        az, el = math.radians(azimuth), math.radians(elevation)
        c = np.asarray(center, float)
        eye = c + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        return cls(tuple(eye), tuple(c), fov_y=fov_y)

    @classmethod
    def parse(cls, text: str, shape_xyz) -> "Camera":
        """A preset by name (:data:`CAMERA_PRESETS`), ``orbit:AZ,EL[,DIST[,FOV]]`` around the volume centre (DIST in
        volume diagonals), or ``EX,EY,EZ:TX,TY,TZ[:FOV]`` in voxels."""
        try:
            if text in CAMERA_PRESETS:
                eye_f, target_f, fov = CAMERA_PRESETS[text]
                nx, ny, nz = (float(v) for v in shape_xyz)
                return cls((eye_f[0] * nx, eye_f[1] * ny, eye_f[2] * nz), (target_f[0] * nx, target_f[1] * ny, target_f[2] * nz), fov_y=fov)
            if text.startswith("orbit:"):
                vals = [float(v) for v in text[6:].split(",")]
                if not 2 <= len(vals) <= 4:
                    raise ValueError
                centre = np.asarray(shape_xyz, float) / 2
                diag = float(np.linalg.norm(shape_xyz))
                dist = (vals[2] if len(vals) > 2 else 1.6) * diag
                return cls.orbit(centre, dist, vals[0], vals[1], vals[3] if len(vals) > 3 else 45.0)
            parts = text.split(":")
            if len(parts) not in (2, 3):
                raise ValueError
            eye, target = ([float(v) for v in p.split(",")] for p in parts[:2])
            if len(eye) != 3 or len(target) != 3:
                raise ValueError
            return cls((eye[0], eye[1], eye[2]), (target[0], target[1], target[2]), fov_y=float(parts[2]) if len(parts) == 3 else 45.0)
        except ValueError:
            raise SettingsError(f"camera {text!r}: use {', '.join(CAMERA_PRESETS)}, orbit:AZ,EL[,DIST[,FOV]] or EX,EY,EZ:TX,TY,TZ[:FOV]") from None

    # -- frame ----------------------------------------------------------------
    @property
    def forward(self) -> np.ndarray:
        f = np.asarray(self.target, float) - np.asarray(self.eye, float)
        return f / np.linalg.norm(f)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = self.forward
        right = np.cross(f, np.asarray(self.up, float))
        right /= np.linalg.norm(right)
        return right, np.cross(right, f), f

    def rays(self, width: int, height: int) -> np.ndarray:
        """Unit ray directions (H, W, 3) through pixel centres, row 0 at the top."""
        right, up, f = self.basis()
        th = math.tan(math.radians(self.fov_y) / 2)
        x = (2 * (np.arange(width) + 0.5) / width - 1) * th * width / height
        y = (1 - 2 * (np.arange(height) + 0.5) / height) * th
        d = f + x[None, :, None] * right + y[:, None, None] * up
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def view_projection(self, width: int, height: int) -> np.ndarray:
        """4×4 clip-from-volume matrix (OpenGL conventions), float64, row-major."""
        right, up, f = self.basis()
        e = np.asarray(self.eye, float)
        view = np.eye(4)
        view[0, :3], view[1, :3], view[2, :3] = right, up, -f
        view[:3, 3] = -view[:3, :3] @ e
        th = math.tan(math.radians(self.fov_y) / 2)
        n, fa = self.near, self.far
        proj = np.zeros((4, 4))
        proj[0, 0] = 1 / (th * width / height)
        proj[1, 1] = 1 / th
        proj[2, 2] = -(fa + n) / (fa - n)
        proj[2, 3] = -2 * fa * n / (fa - n)
        proj[3, 2] = -1
        return proj @ view
