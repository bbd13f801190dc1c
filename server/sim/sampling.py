"""Sampling the density volume at world positions, for :meth:`WeatherService.density_at`.

Positions are (x, y, z) in cells, cell (i, j, k) centred at (i, j, k), like
ellipsoid centres in a scene.  The volume is (nz, ny, nx), as
``Pipeline.density()`` returns it.
"""

from __future__ import annotations

import numpy as np


def trilinear(volume: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Sample a (nz, ny, nx) volume at (x, y, z) points; 0 outside."""
    nz, ny, nx = volume.shape
    padded = np.pad(volume, 1)
    x, y, z = (pts[:, a] + 1.0 for a in range(3))   # padded coordinates
    inside = (x >= 0) & (x <= nx + 1) & (y >= 0) & (y <= ny + 1) & (z >= 0) & (z <= nz + 1)
    x, y, z = np.clip(x, 0, nx + 1), np.clip(y, 0, ny + 1), np.clip(z, 0, nz + 1)
    i0, j0, k0 = (np.minimum(np.floor(c).astype(int), n) for c, n in ((x, nx), (y, ny), (z, nz)))
    fx, fy, fz = x - i0, y - j0, z - k0
    out = np.zeros(len(pts))
    for dk, wz in ((0, 1 - fz), (1, fz)):
        for dj, wy in ((0, 1 - fy), (1, fy)):
            for di, wx in ((0, 1 - fx), (1, fx)):
                out += wz * wy * wx * padded[k0 + dk, j0 + dj, i0 + di]
    return np.where(inside, out, 0.0)
