"""The viewer's smoothing on the GPU: cld bit-planes in, the exact atlas out (``kernels/glsl/smoothing.glsl``).

Theory of operation
-------------------
With the cell codec a viewer receives the automaton's cloud bit-plane every
tick and must rebuild the server's atlas bit for bit.  :class:`GLSmoothing` is
:class:`flatcloud.proto.smoothing.SmoothingHistory` on the GPU, with the same
methods and the same semantics (spread smoothing's snapshots and blend
included):

* the last ``smoothing.history`` packed cld planes live in a ring buffer on
  the GPU; :meth:`push` uploads one plane (``4·nz·ny·ceil(nx/32)`` bytes) and
  runs the passes, :meth:`restart` fills the ring with one plane;
* the temporal, x, y and z passes run as compute shaders in uint arithmetic,
  the z pass (or, when spread, the blend of the two finished snapshots)
  quantising ``(sums·max + total/2) // total`` exactly into the **integer
  atlas** texture (R8UI/R16UI, what the frame hash covers) and writing
  ``float32(q) / float32(max)``, the very values
  :meth:`flatcloud.client.renderer.Renderer.upload_atlas` uploads, into the
  **density** texture (R32F) the renderer samples;
* a texel is written only when its value changed, and a flag per slice says
  so: :meth:`changed_tiles` reads back ``nz`` words.

Nothing is read back per tick unless asked: :meth:`atlas` reads the integer
atlas (for the hash and the tests), :meth:`changed_tiles` the flags.

To draw with it, hand it the renderer's own density texture
(``GLSmoothing(ctx, layout, smoothing, density=renderer.density)``) and set
``renderer.lit_valid = False`` when :meth:`changed_tiles` is not empty; do
not upload atlases into that texture meanwhile (texels are written only where
the integer atlas changed, so the two would no longer agree until a restart).

Each program is compiled and dispatched once in a child process first
(:mod:`flatcloud.client.gl_guard`): a driver that would crash on one raises
:class:`~flatcloud.client.gl_guard.GLUnusable` instead, and the cell viewer
smooths in NumPy.

Not thread-safe: use it from the thread that owns the context.
"""

from __future__ import annotations

import numpy as np

from flatcloud.client import gl_guard, shaders
from flatcloud.core.errors import BadInput
from flatcloud.proto import bitplanes, limits
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import Smoothing

#: Weight sums (times spread) must stay below this: the 32-bit sums hold no more (the scene format's limit).
MAX_TOTAL_WEIGHT = limits.MAX_SMOOTHING_WEIGHT
_GROUP = (8, 8)          # local size of kernels/glsl/smoothing.glsl


class GLSmoothing:
    """The atlas of the current tick, computed on the GPU from the cld planes pushed so far.

    ``smoothing`` None means the scene does not smooth (the atlas is cld · max).
    ``cld`` (default: an empty sky) and ``tick`` start the history as
    :meth:`restart` does.  ``density`` is an R32F texture of the atlas's size to
    write the normalised density into (default: one of its own).
    """

    def __init__(self, ctx, layout: AtlasLayout, smoothing: Smoothing | None, cld=None, tick: int = 0, density=None) -> None:
        self.ctx, self.layout = ctx, layout
        self.shape = (layout.nz, layout.ny, layout.nx)
        self.nxw = bitplanes.words_per_row(layout.nx)
        self.plane_bytes = bitplanes.plane_bytes(self.shape)
        h, w = layout.shape
        if density is not None and (tuple(density.size) != (w, h) or density.components != 1 or density.dtype != "f4"):
            raise BadInput(f"the density texture must be {w}x{h} with 1 float32 component, got "
                           f"{density.size[0]}x{density.size[1]} with {density.components} {density.dtype}")
        self.atlas_texture = ctx.texture((w, h), 1, dtype="u1" if layout.bits == 8 else "u2")
        self.atlas_texture.filter = (0x2600, 0x2600)        # NEAREST: integer textures are not filtered
        self.atlas_texture.write(bytes(w * h * layout.dtype.itemsize))
        self.density = density if density is not None else ctx.texture((w, h), 1, dtype="f4")
        if density is None:
            self.density.filter = (0x2601, 0x2601)          # LINEAR, like the renderer's
            self.density.repeat_x = self.density.repeat_y = False
        self.density.write(bytes(w * h * 4))                # tiles past nz are 0, as the renderer's upload has them
        levels = np.arange(layout.max_value + 1, dtype=np.float32) / np.float32(layout.max_value)
        self._lut = ctx.buffer(levels.astype("<f4").tobytes())
        self._changed = ctx.buffer(reserve=4 * layout.nz)
        self._changed.clear()
        self._buffers: list = []
        self._programs: dict = {}
        self._all_changed = True
        self.smoothing: Smoothing | None = None
        self.tick = self.restart_tick = self.published_tick = tick
        self.configure(smoothing, self.empty_plane() if cld is None else cld, tick)

    # -- set-up -------------------------------------------------------------------
    def empty_plane(self) -> np.ndarray:
        return np.zeros(bitplanes.plane_shape(self.shape), np.uint32)

    @property
    def spread(self) -> int:
        return 1 if self.smoothing is None else self.smoothing.spread

    @property
    def ring_len(self) -> int:
        return 1 if self.smoothing is None else self.smoothing.history

    def configure(self, smoothing: Smoothing | None, cld, tick: int) -> None:
        """Change the smoothing (a scene change) and restart the history from ``cld``, the plane of ``tick``."""
        words = self._words(cld)
        if smoothing is not None:
            total = smoothing.total_weight() * smoothing.spread
            if total >= MAX_TOTAL_WEIGHT:
                raise BadInput(f"smoothing {smoothing} sums weights to {total}, over the 32-bit limit the atlas is computed in")
        programs = self._build(smoothing)
        self._release_resources()
        self._programs, self.smoothing = programs, smoothing
        cells = self.layout.nx * self.layout.ny * self.layout.nz
        self._ring = self.ctx.buffer(reserve=self.plane_bytes * self.ring_len)
        self._sums = [self.ctx.buffer(reserve=4 * cells) for _ in range(2)] if smoothing is not None else []
        self._snapshots = [self.ctx.buffer(reserve=4 * cells) for _ in range(2)] if self.spread > 1 else []
        self._buffers = [self._ring, *self._sums, *self._snapshots]
        self._restart(words, tick)

    def _build(self, smoothing: Smoothing | None) -> dict:
        lay = self.layout
        base = dict(NX=lay.nx, NY=lay.ny, NZ=lay.nz, NXW=self.nxw, COLS=lay.cols, ATLAS_MAX=f"{lay.max_value}u",
                    ATLAS_FORMAT="r8ui" if lay.bits == 8 else "r16ui")
        passes: dict[str, dict] = {}
        if smoothing is None:
            passes["bits"] = {}
        else:
            sm = smoothing
            window = dict(RADIUS=sm.radius, FRAMES=sm.frames, RING=sm.history, SPREAD=sm.spread,
                          WS="uint[](" + ",".join(f"{w}u" for w in sm.spatial_weights()) + ")",
                          WT="uint[](" + ",".join(f"{w}u" for w in sm.temporal_weights()) + ")",
                          TOTAL=f"{sm.total_weight()}u")
            for name in ("t", "x", "y"):
                passes[name] = window
            if sm.spread > 1:
                passes["z_sums"] = window
                passes["blend"] = dict(window, TOTAL=f"{sm.total_weight() * sm.spread}u")
            else:
                passes["z_atlas"] = window
        # the largest buffer a pass indexes: the ring, the sums and snapshots (4 bytes a cell)
        probe_bytes = max(self.plane_bytes * (1 if smoothing is None else smoothing.history), 4 * lay.nx * lay.ny * lay.nz) + 4096
        programs = {}
        try:
            for name, d in passes.items():
                defines = {**base, **d, f"PASS_{name.upper()}": 1}
                source = shaders.source("smoothing.glsl", "COMPUTE", defines)
                gl_guard.check(self.ctx, "smoothing.glsl", source, defines, probe_bytes)   # GLUnusable if it would crash us
                programs[name] = self.ctx.compute_shader(source)
        except BaseException:
            for prog in programs.values():
                prog.release()
            raise
        return programs

    def _release_resources(self) -> None:
        for obj in (*self._buffers, *self._programs.values()):
            obj.release()
        self._buffers, self._programs = [], {}

    def release(self) -> None:
        self._release_resources()
        for obj in (self._lut, self._changed, self.atlas_texture):
            obj.release()

    # -- input ----------------------------------------------------------------------
    def _words(self, cld) -> np.ndarray:
        """``cld`` as the packed plane: uint32 words (nz, ny, ceil(nx/32)), or a bool/0-1 field (nz, ny, nx)."""
        if isinstance(cld, (bytes, bytearray, memoryview)):
            if len(cld) != self.plane_bytes:
                raise BadInput(f"a cld plane of the {self.layout.nx}x{self.layout.ny}x{self.layout.nz} grid has "
                               f"{self.plane_bytes} bytes, got {len(cld)}")
            cld = np.frombuffer(cld, "<u4").reshape(bitplanes.plane_shape(self.shape))
        a = np.asarray(cld)
        words_shape = bitplanes.plane_shape(self.shape)
        if a.shape == words_shape and a.dtype.kind == "u" and a.dtype.itemsize == 4:
            if not bitplanes.padding_clear(a, self.layout.nx):
                raise BadInput(f"cld plane has bits set past x = {self.layout.nx} (the padding must be 0)")
            return np.ascontiguousarray(a, "<u4")
        if a.shape == self.shape and (a.dtype == bool or (a.dtype.kind in "ui" and not ((a != 0) & (a != 1)).any())):
            return bitplanes.pack(a.astype(bool))
        raise BadInput(f"cld must be packed words {words_shape} uint32 or a 0/1 field {self.shape}, "
                       f"got {a.shape} {a.dtype}")

    # -- the history -------------------------------------------------------------------
    def restart(self, cld, tick: int) -> None:
        """Start over as if ``cld`` had been the cloud plane at every past tick (SmoothingHistory.restart)."""
        self._restart(self._words(cld), tick)

    def _restart(self, words: np.ndarray, tick: int) -> None:
        data = words.tobytes()
        for slot in range(self.ring_len):
            self._ring.write(data, offset=slot * self.plane_bytes)
        self._head = 0                      # ring slot of the newest plane
        self.tick = self.restart_tick = self.published_tick = tick
        if self.spread > 1:
            self._smooth(0, into=self._snapshots[1])
            self.ctx.copy_buffer(self._snapshots[0], self._snapshots[1])
        self._all_changed = True
        self._update(force=True)

    def load(self, history) -> None:
        """Take over a :class:`~flatcloud.proto.smoothing.SmoothingHistory` (a cell keyframe's): its smoothing,
        planes, spread snapshots and ticks; the next push continues exactly as the history's would."""
        planes = list(history.history)                 # newest first, bool (nz, ny, nx)
        self.configure(history.smoothing, planes[0], history.tick)
        for back, plane in enumerate(planes[:self.ring_len]):
            self._ring.write(self._words(plane).tobytes(), offset=((-back) % self.ring_len) * self.plane_bytes)
        if self.spread > 1:
            for buf, sums in zip(self._snapshots, history.snapshots):
                buf.write(np.ascontiguousarray(sums, "<u4").tobytes())
        self.tick, self.published_tick, self.restart_tick = history.tick, history.published_tick, history.restart_tick
        self._all_changed = True
        self._update(force=True)

    def push(self, cld, tick: int) -> None:
        """The cld plane of ``tick`` (the tick just reached); finishes a spread snapshot when one is due."""
        words = self._words(cld)
        self._head = (self._head + 1) % self.ring_len
        self._ring.write(words.tobytes(), offset=self._head * self.plane_bytes)
        self.tick = tick
        n = self.spread
        if n > 1:
            start = tick - (n - 1)
            if start > self.restart_tick and start % n == 0:
                # the snapshot of tick `start` (n - 1 planes back) becomes the newer one
                older = self._snapshots[0]
                self._smooth(n - 1, into=older)
                self._snapshots = [self._snapshots[1], older]
                self.published_tick = tick
        self._update(force=False)

    # -- the passes ----------------------------------------------------------------------
    def _groups(self) -> tuple[int, int, int]:
        return -(-self.layout.nx // _GROUP[0]), -(-self.layout.ny // _GROUP[1]), self.layout.nz

    def _smooth(self, back: int, into=None) -> None:
        """t, x and y passes of the plane ``back`` pushes ago into sums[0]; then the z pass into ``into``, if given."""
        p, (a, b), groups = self._programs, self._sums, self._groups()
        self._ring.bind_to_storage_buffer(0)
        a.bind_to_storage_buffer(1)
        p["t"]["u_newest"].value = (self._head - back) % self.ring_len
        p["t"].run(*groups)
        self.ctx.memory_barrier()
        for name, src, dst in (("x", a, b), ("y", b, a)):
            src.bind_to_storage_buffer(4)
            dst.bind_to_storage_buffer(1)
            p[name].run(*groups)
            self.ctx.memory_barrier()
        if into is not None:
            a.bind_to_storage_buffer(4)
            into.bind_to_storage_buffer(1)
            p["z_sums"].run(*groups)
            self.ctx.memory_barrier()

    def _update(self, force: bool) -> None:
        """Write the current tick's atlas and density (only the texels that changed, unless ``force``)."""
        p = self._programs
        self.atlas_texture.bind_to_image(0, read=True, write=True)
        self.density.bind_to_image(1, read=False, write=True)
        self._changed.bind_to_storage_buffer(2)
        self._lut.bind_to_storage_buffer(3)
        if self.smoothing is None:
            prog = p["bits"]
            self._ring.bind_to_storage_buffer(0)
        elif self.spread > 1:
            prog = p["blend"]
            self._snapshots[0].bind_to_storage_buffer(4)
            self._snapshots[1].bind_to_storage_buffer(5)
            prog["u_m"].value = min(self.tick - self.published_tick, self.spread - 1)
        else:
            self._smooth(0)
            prog = p["z_atlas"]
            self._sums[0].bind_to_storage_buffer(4)
        prog["u_force"].value = force
        prog.run(*self._groups())
        self.ctx.memory_barrier()

    # -- output ----------------------------------------------------------------------------
    def atlas(self) -> np.ndarray:
        """The integer atlas of the current tick read back, (rows·ny, cols·nx) uint8/uint16."""
        lay = self.layout
        return np.frombuffer(self.atlas_texture.read(), lay.dtype).reshape(lay.shape).copy()

    def changed_tiles(self) -> tuple[int, ...]:
        """Slices whose atlas texels changed since the last call (all of them after a restart)."""
        flags = np.frombuffer(self._changed.read(), np.uint32)
        self._changed.clear()
        everything, self._all_changed = self._all_changed, False
        if everything:
            return tuple(range(self.layout.nz))
        return tuple(int(z) for z in np.flatnonzero(flags))


def gl_quantise(ctx, sums, totals, bits: int) -> np.ndarray:
    """``quantise()`` of kernels/glsl/smoothing.glsl over pairs (sums[n], totals[n]), on the GPU: its exactness tests.

    Each sum must be at most its total, and 1 <= total < 2^32 (as in the atlas passes).
    """
    s, t = (np.asarray(a, dtype=np.uint64).ravel() for a in (sums, totals))
    if s.shape != t.shape or not s.size:
        raise BadInput(f"sums and totals must be non-empty and of one length, got {s.size} and {t.size}")
    if (t < 1).any() or (t >= MAX_TOTAL_WEIGHT).any() or (s > t).any():
        raise BadInput("every total must be in 1..2^32-1 and every sum at most its total")
    lay = AtlasLayout(1, 1, 1, bits)
    defines = dict(NX=1, NY=1, NZ=1, NXW=1, COLS=1, ATLAS_MAX=f"{lay.max_value}u", PASS_QUANTISE=1)
    source = shaders.source("smoothing.glsl", "COMPUTE", defines)
    gl_guard.check(ctx, "smoothing.glsl", source, defines)
    prog = ctx.compute_shader(source)
    pairs = ctx.buffer(np.stack([s, t], axis=1).astype("<u4").tobytes())
    out = ctx.buffer(reserve=4 * s.size)
    try:
        gx = min(-(-s.size // (_GROUP[0] * _GROUP[1])), 1024)
        rows = -(-s.size // (gx * _GROUP[0]))
        pairs.bind_to_storage_buffer(0)
        out.bind_to_storage_buffer(1)
        prog["u_count"].value = s.size
        prog.run(gx, -(-rows // _GROUP[1]), 1)
        ctx.memory_barrier()
        return np.frombuffer(out.read(), np.uint32).copy()
    finally:
        for obj in (prog, pairs, out):
            obj.release()
