"""Skipping what is empty: the occupancy bricks, when skipping pays (the measured cost model) and what the
passes then draw, planned in NumPy.  No GL here: :class:`~flatcloud.client.renderer.Renderer` asks these and
draws; ``client/web/src/skip.js`` is the page's copy (the same rules, checked by tests/proto/test_shared_constants.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flatcloud.client.camera import Camera
from flatcloud.proto.atlas import AtlasLayout

#: Occupancy bricks: BRICK x BRICK voxels in x and y, one voxel (one tile) in z (2 rather than 4: the
#: grown bricks hug the cloud closer, ~10% less light and view work on the built-in scene, measured).
BRICK = 2
assert BRICK & (BRICK - 1) == 0 and BRICK <= 8, "the gather indexes a brick's voxels by shifts (kernels/glsl/light_gather.glsl)"
#: Skipping what is empty (``LightSettings.skip_empty``) pays only while the work it leaves out is worth
#: more than its bookkeeping: each quad it draws instead of a whole slice costs a set-up and a draw of its
#: own.  A pass skips when (share of the whole pass's work it still does) x (that work) + (its quads) x
#: (a quad's cost in the same work) is less than the whole pass's work, and takes the whole-slice path (the
#: same picture) otherwise: the light pass counts voxels gathered, the share of bricks its gather reaches
#: and DrawSlice's runs; the view pass counts fragments, the share of the slices' area its quads cover and
#: their number.  The costs were fitted on llvmpipe (2 cores) over `flatcloud bench render --occupancy
#: 5,10,...,100 --forced` (clustered bricks, 64³, 64 slices) at 256² and 512², two camera distances: a
#: DrawSlice run costs about as much as gathering 15 to 24 voxels (the light pass's crossover on 64³ lies
#: between 66% and 75% of the bricks reached, ~3700-4200 runs), a view quad about 110 fragments (least
#: squares over 48 passes); 20 and 100 taken.  docs/benchmarks.md "Skipping only where it pays" has the sweep.
LIGHT_QUAD_VOXELS = 20.0
VIEW_QUAD_FRAGMENTS = 100.0


@dataclass(frozen=True)
class SkipRule:
    """What skipping costs against what it saves, in units of the whole path's work (measured)."""
    light_quad_voxels: float = LIGHT_QUAD_VOXELS     # one DrawSlice quad costs as much as gathering this many voxels
    view_quad_fragments: float = VIEW_QUAD_FRAGMENTS  # one view quad costs as much as this many fragments
    always: bool = False                             # skip whatever it costs (the benchmarks' "forced")


def light_skip_pays(reach: float, quads: int, voxels: int, rule: SkipRule) -> bool:
    """Whether a light pass that gathers the ``reach`` share of ``voxels`` and draws ``quads`` is cheaper than the whole pass."""
    return rule.always or reach * voxels + rule.light_quad_voxels * quads < voxels


def view_skip_pays(area: float, quads: int, fragments: float, rule: SkipRule) -> bool:
    """Whether a view pass over the ``area`` share of the whole slices (``fragments``), in ``quads``, is cheaper than the whole pass."""
    return rule.always or area * fragments + rule.view_quad_fragments * quads < fragments


def dilate(mask: np.ndarray, axes=(0, 1, 2)) -> np.ndarray:
    """``mask`` grown by one cell along ``axes`` (all three: the 26-neighbourhood): the cells a
    trilinear fetch next to an occupied one can reach."""
    out = mask.copy()
    for axis in axes:
        lo, hi = [slice(None)] * mask.ndim, [slice(None)] * mask.ndim
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        grown = out.copy()
        grown[tuple(lo)] |= out[tuple(hi)]
        grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def ranges(occupied: np.ndarray, cell: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``occupied`` (rows, cells), the voxel range [lo, hi) its occupied cells span (lo == hi: none)."""
    has = occupied.any(axis=1)
    first = np.argmax(occupied, axis=1)
    last = occupied.shape[1] - np.argmax(occupied[:, ::-1], axis=1)
    return np.where(has, first * cell, 0), np.where(has, np.minimum(last * cell, n), 0)


def brick_max(slices: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Max per brick of density slices (k, ny, nx) -> (k, by, bx), ``shape`` = (by, bx) = (ceil(ny/BRICK), ceil(nx/BRICK))."""
    k, ny, nx = slices.shape
    by, bx = shape
    padded = np.zeros((k, by * BRICK, bx * BRICK), np.float32)
    padded[:, :ny, :nx] = slices
    return padded.reshape(k, by, BRICK, bx, BRICK).max(axis=(2, 4))


def cells_along(layout: AtlasLayout, mask: np.ndarray, m: int) -> tuple[np.ndarray, tuple[int, int]]:
    """A brick mask (nz, by, bx) as voxel slices along axis m: (n_m, cells along others[0], cells along
    others[1]), and the cells' sizes in voxels along those two axes."""
    lay = layout
    if m == 2:
        return mask.transpose(0, 2, 1), (BRICK, BRICK)
    if m == 0:
        return np.repeat(mask.transpose(2, 1, 0), BRICK, axis=0)[:lay.nx], (BRICK, 1)
    return np.repeat(mask.transpose(1, 2, 0), BRICK, axis=0)[:lay.ny], (BRICK, 1)


def rects(layout: AtlasLayout, cells: np.ndarray, size: tuple[int, int], m: int) -> np.ndarray:
    """(slices, 4): lo1, hi1, lo2, hi2, the voxel rectangle of each slice's occupied cells (empty: lo == hi)."""
    others = [a for a in range(3) if a != m]
    n = (layout.nx, layout.ny, layout.nz)
    lo1, hi1 = ranges(np.any(cells, axis=2), size[0], n[others[0]])
    lo2, hi2 = ranges(np.any(cells, axis=1), size[1], n[others[1]])
    empty = (hi1 <= lo1) | (hi2 <= lo2)
    return np.stack([lo1, np.where(empty, lo1, hi1), lo2, np.where(empty, lo2, hi2)], axis=1)


def draw_runs(cells: np.ndarray) -> tuple[np.ndarray, ...]:
    """The runs DrawSlice draws when skipping (see Renderer._draw_cells): (k, lo1, hi1, lo2, hi2) per run, in
    cells of the unpadded slice, sorted by slice k."""
    grown = dilate(np.pad(cells, ((0, 0), (1, 1), (1, 1))), axes=(1, 2)).transpose(0, 2, 1)   # (k, row, run axis)
    edge = np.zeros(grown.shape[:2] + (1,), bool)
    starts = grown & ~np.concatenate([edge, grown[:, :, :-1]], axis=2)
    ends = grown & ~np.concatenate([grown[:, :, 1:], edge], axis=2)
    k, b2, b1 = np.nonzero(starts)
    _, _, e1 = np.nonzero(ends)             # the same rows in the same order: run i is starts[i]..ends[i]
    return k, b1 - 1, e1, b2 - 1, b2        # [lo, hi)


def fragments(layout: AtlasLayout, camera: Camera, size: tuple[int, int], planes: np.ndarray, m: int) -> float:
    """About how many fragments the whole view slices at ``planes`` (along axis m) draw into an image
    of ``size``: each slice's projected area in pixels, at most the image's (a slice reaching behind
    the eye: the image's)."""
    lay = layout
    n = (lay.nx, lay.ny, lay.nz)
    others = [a for a in range(3) if a != m]
    w, h = size
    corners = np.ones((len(planes), 4, 4))
    corners[:, :, m] = planes[:, None]
    for v, (c1, c2) in enumerate([(0, 0), (1, 0), (1, 1), (0, 1)]):      # around the quad
        corners[:, v, others[0]] = c1 * n[others[0]]
        corners[:, v, others[1]] = c2 * n[others[1]]
    clip = corners @ camera.view_projection(w, h).T
    behind = np.any(clip[..., 3] <= camera.near, axis=1)
    xy = clip[..., :2] / np.where(clip[..., 3:] > camera.near, clip[..., 3:], 1.0) * (np.array([w, h]) / 2)
    x, y = xy[..., 0], xy[..., 1]
    area = np.abs(np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)) / 2     # shoelace
    return float(np.where(behind, w * h, np.minimum(area, w * h)).sum())


def view_cells(layout: AtlasLayout, occupancy: np.ndarray, planes: np.ndarray, m: int):
    """What the skipping view pass would draw for the slices at ``planes`` (along axis m): the cells a
    trilinear fetch can see an occupied voxel through, the occupied cells of the two voxel slices a
    plane samples grown by a cell, (slices, cells1, cells2); each slice's box around them (slices, 4);
    whether a slice is one quad over its box (its cells fill most of it); the cells' sizes."""
    lay = layout
    n = (lay.nx, lay.ny, lay.nz)
    k0 = np.clip(np.floor(planes - 0.5).astype(int), 0, n[m] - 1)
    k1 = np.minimum(k0 + 1, n[m] - 1)
    occupied = occupancy > 0
    if m == 2:
        cells, (s1, s2) = cells_along(layout, occupied, m)
    else:           # cells_along(layout, occupied, m)[k] without repeating every brick BRICK times first: brick k // BRICK
        cells, (s1, s2) = occupied.transpose(2, 1, 0) if m == 0 else occupied.transpose(1, 2, 0), (BRICK, 1)
        k0, k1 = k0 // BRICK, k1 // BRICK
    seen = dilate(cells[k0] | cells[k1], axes=(1, 2))
    box = rects(layout, seen, (s1, s2), m)
    count = seen.sum(axis=(1, 2))
    box_cells = -(-(box[:, 1] - box[:, 0]) // s1) * -(-(box[:, 3] - box[:, 2]) // s2)
    whole = (count > 0) & (2 * count >= box_cells)
    return seen, box, whole, (s1, s2)


def view_work(layout: AtlasLayout, view, m: int) -> tuple[int, float]:
    """(quads, voxel area) the skipping view pass would draw, from view_cells, without building them."""
    seen, box, whole, (s1, s2) = view
    lay = layout
    n = (lay.nx, lay.ny, lay.nz)
    others = [a for a in range(3) if a != m]
    apart = seen[~whole]
    quads = int(whole.sum()) + int(apart.sum())
    w1 = np.minimum(np.arange(1, seen.shape[1] + 1) * s1, n[others[0]]) - np.arange(seen.shape[1]) * s1
    w2 = np.minimum(np.arange(1, seen.shape[2] + 1) * s2, n[others[1]]) - np.arange(seen.shape[2]) * s2
    boxes = ((box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2]))[whole].sum()
    return quads, float(boxes + w1 @ apart.sum(axis=0) @ w2)


def view_quads(layout: AtlasLayout, planes: np.ndarray, m: int, view) -> tuple[np.ndarray, np.ndarray]:
    """The view slices (plane positions back to front) as quads over only where a trilinear fetch can
    see an occupied voxel (view_cells; ``view``: its result for these planes, if at hand).  A slice
    whose cells fill most of their box is one quad around them; another, one quad per cell
    (neighbours share their corners exactly, so no fragment is drawn twice or missed).  Returns each
    quad's plane and voxel rectangle (lo1, hi1, lo2, hi2), in drawing order."""
    lay = layout
    n = (lay.nx, lay.ny, lay.nz)
    others = [a for a in range(3) if a != m]
    seen, box, whole, (s1, s2) = view
    one = np.nonzero(whole)[0]
    sl, a, b = np.nonzero(seen & ~whole[:, None, None])
    pieces = np.stack([a * s1, np.minimum((a + 1) * s1, n[others[0]]), b * s2, np.minimum((b + 1) * s2, n[others[1]])], axis=1)
    index = np.concatenate([one, sl])
    order = np.argsort(index, kind="stable")       # back to front, slice by slice
    return planes[index][order], np.concatenate([box[one], pieces])[order]
