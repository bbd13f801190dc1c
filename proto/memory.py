"""What a viewer's memory is bounded by: a function of the grid and the smoothing window (sans-I/O).

proto/README.md ("Viewer memory") states these formulas; this module evaluates
them, so that a viewer can refuse a scene it has no room for before the first
frame, and ``flatcloud bench viewer-memory`` can set the stated bound beside the
peak it measures.  A conforming viewer keeps the cld planes packed (32 cells a
word), smooths a slab of layers at a time (proto/smoothing.py ``slabs``) and
decodes a stream a chunk of values at a time (proto/cells.py), so no term below
holds one byte per cell of the grid besides the atlas and the spread snapshots.

The terms, for a grid of C cells, a packed plane of W bytes and an atlas of A bytes:

* **held**, between frames: the H = frames + spread − 1 planes of the window
  (H·W), the two spread snapshots (2·C·b, b the bytes of the blend's integer
  type) and the atlas (A).
* **peak of a frame**, on top of what is held (the replica changes only once a
  frame applied, so both stand at once): the P planes a keyframe carries
  (frames + 3·spread − 2 with spread, else frames), then the larger of the
  decoding's scratch and the smoothing's (two snapshots and a slab's scratch),
  or the new atlas once only the window's planes are left.
* **the frame itself**: its bytes twice (as received and as parsed), and a
  megabyte of Python's own objects.
"""

from __future__ import annotations

from dataclasses import dataclass

from flatcloud.proto import bitplanes, cells, limits, varint_streams
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.cell_stream import StepRule
from flatcloud.proto.messages import CellSettings
from flatcloud.proto.smoothing import Smoothing, slabs, sums_dtype


#: Python's own objects while a frame applies (the parsed message, lists of planes, NumPy's small arrays).
BOOKKEEPING = 1 << 20


@dataclass(frozen=True)
class ViewerMemory:
    """Bytes a viewer of one scene needs: ``held`` between frames, ``frame`` more at a frame's peak (besides
    the frame's own bytes, :meth:`total` adds them)."""

    held: int
    frame: int
    parts: dict[str, int]

    def peak(self, frame_bytes: int = 0) -> int:
        """What a frame of ``frame_bytes`` bytes adds at its peak to what is held: its scratch, the frame twice."""
        return self.frame + 2 * frame_bytes

    def total(self, frame_bytes: int = 0) -> int:
        """The bound for a frame of ``frame_bytes`` bytes: what is held and the frame's :meth:`peak`."""
        return self.held + self.peak(frame_bytes)


def _slab_scratch(layout: AtlasLayout, sm: Smoothing | None) -> tuple[int, int]:
    """(sums, atlas): the scratch of one slab's smoothing sums (its planes unpacked, the sums, a pass's output
    and a weighted slice), and of one slab of the atlas (a spread blend, the quantisation's 32-bit product
    and its texels; without spread, the slab's sums first)."""
    shape = (layout.nz, layout.ny, layout.nx)
    layer, row = layout.ny * layout.nx, layout.ny * bitplanes.words_per_row(layout.nx) * 32
    radius = 0 if sm is None else sm.radius
    z0, z1 = slabs(shape, radius)[0]
    depth = min(layout.nz, z1 - z0 + 2 * radius)                       # the slab and its halo, in layers
    quantise = (z1 - z0) * layer * (4 + layout.dtype.itemsize)
    if sm is None:
        return 0, (z1 - z0) * row + quantise
    sums = depth * row + 3 * depth * layer * sums_dtype(sm.total_weight()).itemsize
    if sm.spread == 1:
        return sums, sums + quantise
    return sums, (z1 - z0) * layer * 2 * sums_dtype(sm.total_weight() * sm.spread).itemsize + quantise


def _decode_scratch(shape: tuple[int, int, int]) -> int:
    """Scratch of decoding one cell delta: the wind-shifted copy and the result, then the most any method adds.
    That is SPLIT's: its clear words and running counts (3 planes' worth) beside a chunk of stream values and a
    piece of decompressed bytes; an XOR plane decompressed (1 plane) and RUNS's marker plane with a chunk and
    a piece stay under it.  A streaming zstd decoder also holds the frame's window, at most
    ``MAX_STREAM_WINDOW_BYTES`` (larger windows are refused)."""
    w = bitplanes.plane_bytes(shape)
    return 2 * w + 3 * w + 64 * varint_streams.STREAM_CHUNK_VALUES + (4 << 20) + limits.MAX_STREAM_WINDOW_BYTES


#: A JavaScript engine's own heap while a frame applies: V8's young generation (semi-spaces of up to 16 MiB)
#: fills with the parsed message and the decoder's small objects before a scavenge frees them.
JS_HEAP = 16 << 20


def cell_viewer(layout: AtlasLayout, settings: CellSettings, effects, page: bool = False) -> ViewerMemory:
    """The bound of a cell-codec viewer of this scene, as client/cell_replica.py and the page's decoder
    (client/web/src) keep it.  ``page``: the page's decoder, which also hands on the new atlas as float32
    densities for its renderer (4 bytes a texel beside the new atlas) and runs in a JS engine (:data:`JS_HEAP`
    instead of :data:`BOOKKEEPING`)."""
    shape = (layout.nz, layout.ny, layout.nx)
    c = layout.nz * layout.ny * layout.nx
    w = bitplanes.plane_bytes(shape)
    a = layout.shape[0] * layout.shape[1] * layout.dtype.itemsize
    rule = StepRule.of(settings, effects, layout.nz)
    sm, frames, spread = rule.smoothing, rule.frames, rule.spread
    window = frames + spread - 1
    planes = cells.max_keyframe_planes(frames, spread)
    snapshots = 2 * c * sums_dtype(sm.total_weight() * spread).itemsize if sm is not None and spread > 1 else 0
    sums, atlas = _slab_scratch(layout, sm)
    decode = _decode_scratch(shape)
    held = window * w + snapshots + a
    # decoding (every plane of the keyframe), the snapshots' sums (every plane still), the atlas (the window's)
    floats = 4 * layout.shape[0] * layout.shape[1] if page else 0
    own = JS_HEAP if page else BOOKKEEPING
    frame = max(planes * w + decode, planes * w + snapshots + sums, window * w + snapshots + a + max(atlas, floats)) + own
    return ViewerMemory(held, frame, {
        "window planes": window * w, "keyframe planes": planes * w, "snapshots": snapshots, "atlas": a,
        "decode scratch": decode, "sums scratch": sums, "atlas scratch": atlas, "density": floats, "bookkeeping": own})

