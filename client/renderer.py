"""The moderngl renderer: atlas on the GPU, the light pass (Algorithm 1; in the ms mode also the
octaves and the sky pass), the view pass.

Headless through EGL (Mesa llvmpipe here, any GPU driver elsewhere) or on a
window's context.  Needs OpenGL 4.3 (compute shaders, image store).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import moderngl
import numpy as np

from flatcloud.client import shaders
from flatcloud.client import skip as skipping
from flatcloud.client.gl_support import check_view, composited, create_headless_context, set_uniform
from flatcloud.client.camera import Camera
from flatcloud.client.lighting import LightGeometry, LightSettings, SettingsError, major_axis, slice_positions
from flatcloud.proto.atlas import AtlasLayout



@dataclass
class RenderStats:
    uploads: int = 0            # full atlas uploads
    tile_uploads: int = 0       # tiles uploaded after deltas
    light_passes: int = 0
    light_slices: int = 0       # slices drawn into the light buffer (skipping leaves out the empty ones)
    view_passes: int = 0
    light_path: str = ""        # the last light pass's: "skip", "whole" (skipping would not pay) or "off" (skip_empty=False)
    view_path: str = ""         # the last view pass's, the same
    gl_calls: dict = field(default_factory=dict)


class Renderer:
    """Draws one atlas replica.  Not thread-safe; use it from the thread that owns the context."""

    def __init__(self, layout: AtlasLayout, ctx: moderngl.Context | None = None) -> None:
        self.ctx = ctx or create_headless_context()
        self.layout = layout
        self.stats = RenderStats()
        h, w = layout.shape
        ctx = self.ctx
        self.density = ctx.texture((w, h), 1, dtype="f4")
        self.lit = ctx.texture((w, h), 4, dtype="f4")
        self.octaves = ctx.texture((w, h), 4, dtype="f4")      # the ms mode's O_0..O_3
        for tex in (self.density, self.lit, self.octaves):
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
        self.lit_valid = False
        # max density per brick (nz, ceil(ny/BRICK), ceil(nx/BRICK)), normalised; what both passes skip by
        self.occupancy = np.zeros((layout.nz, -(-layout.ny // skipping.BRICK), -(-layout.nx // skipping.BRICK)), np.float32)
        #: per (view axis, slice count): _view_cells in slice_positions order and their _view_work (the
        #: occupancy's alone; cleared whenever it changes)
        self._view_cache: dict[tuple[int, int], tuple[tuple, tuple[int, float]]] = {}
        self._density_fbo = ctx.framebuffer(color_attachments=[self.density])
        self._lit_fbo = ctx.framebuffer(color_attachments=[self.lit, self.octaves])
        self._lit_only_fbo = ctx.framebuffer(color_attachments=[self.lit])     # what a skipping pass outside ms clears
        self._partial: LightSettings | None = None     # the settings of the last light pass, when it skipped
        self._blocks = ctx.buffer(reserve=8)              # the 8x8 blocks a skipping dispatch computes
        grid = (layout.nx, layout.ny, layout.nz)
        atlas: dict[str, object] = {"ATLAS_COLS": layout.cols}         # kernels/glsl/flat3d.glsl: the tile lookup's divisor a constant
        self._gather = ctx.compute_shader(shaders.source("light_gather.glsl", "COMPUTE", atlas))
        self._draw_slice = ctx.program(vertex_shader=shaders.source("light_draw_slice.glsl", "VERTEX", atlas),
                                       fragment_shader=shaders.source("light_draw_slice.glsl", "FRAGMENT", atlas))
        self._views = {}
        self._sky = ctx.compute_shader(shaders.source("light_sky.glsl", "COMPUTE", atlas))
        for mode, extra in (("lit", {}), ("unlit", {"UNLIT": 1}), ("single", {"SINGLE_SCATTERING": 1}),
                            ("ms", {"MULTIPLE_SCATTERING": 1})):
            defines = {**extra, **atlas}
            self._views[mode] = ctx.program(vertex_shader=shaders.source("view_pass.glsl", "VERTEX", defines),
                                            fragment_shader=shaders.source("view_pass.glsl", "FRAGMENT", defines))
        for prog in (self._gather, self._draw_slice, self._sky, *self._views.values()):
            set_uniform(prog, "u_grid", grid)
            set_uniform(prog, "u_cols", layout.cols)
        self._raymarch = ctx.program(vertex_shader=shaders.source("raymarch.glsl", "VERTEX", atlas),
                                     fragment_shader=shaders.source("raymarch.glsl", "FRAGMENT", atlas))
        set_uniform(self._raymarch, "u_grid", grid)
        set_uniform(self._raymarch, "u_cols", layout.cols)
        quad = np.array([-1, -1, 1, -1, -1, 1, -1, 1, 1, -1, 1, 1], dtype="f4")
        quad_buffer = ctx.buffer(quad.tobytes())
        self._quad = ctx.vertex_array(self._draw_slice, [(quad_buffer, "2f", "in_corner")])
        self._raymarch_quad = ctx.vertex_array(self._raymarch, [(quad_buffer, "2f", "in_corner")])
        self._buffers: dict[tuple[int, int], tuple[moderngl.Texture, moderngl.Framebuffer]] = {}   # light buffers by size
        self._targets: dict[tuple[int, int], moderngl.Framebuffer] = {}                           # view targets by size
        self._slice_vbo = None
        #: when skipping what is empty pays (SkipRule(always=True): whatever it costs, as the benchmarks' "forced")
        self.skip_rule = skipping.SkipRule()

    # -- the atlas ------------------------------------------------------------
    def _normalised(self, pixels: np.ndarray) -> np.ndarray:
        return (pixels.astype(np.float32) / np.float32(self.layout.max_value)).astype("f4")


    def upload_atlas(self, atlas: np.ndarray) -> None:
        if atlas.shape != self.layout.shape:
            raise ValueError(f"atlas shape {atlas.shape} does not match the layout {self.layout.shape}")
        pixels = self._normalised(atlas)
        self.density.write(pixels.tobytes())
        self.occupancy[:] = skipping.brick_max(self.layout.unpack(pixels), self.occupancy.shape[1:])
        self._view_cache.clear()
        self.stats.uploads += 1
        self.lit_valid = False

    def tiles_changed(self, tiles) -> None:
        """The density texture's listed slices were written on the GPU (GLSmoothing): read those tiles
        back and recompute their occupancy; the lit atlas is stale if any changed."""
        lay = self.layout
        tiles = [int(z) for z in tiles]
        bad = [z for z in tiles if not 0 <= z < lay.nz]
        if bad:
            raise ValueError(f"tiles {bad} outside 0..{lay.nz - 1}")
        for z in tiles:
            r, c = lay.tile_origin(z)
            tile = np.frombuffer(self._density_fbo.read(viewport=(c, r, lay.nx, lay.ny), components=1, dtype="f4"), "f4")
            self.occupancy[z] = skipping.brick_max(tile.reshape(1, lay.ny, lay.nx), self.occupancy.shape[1:])[0]
            self._view_cache.clear()
        if tiles:
            self.lit_valid = False

    def update_tiles(self, atlas: np.ndarray, tiles) -> None:
        """Upload only the listed slices (after a delta)."""
        lay = self.layout
        for z in tiles:
            r, c = lay.tile_origin(z)
            pixels = self._normalised(atlas[r:r + lay.ny, c:c + lay.nx])
            self.density.write(pixels.tobytes(), viewport=(c, r, lay.nx, lay.ny))
            self.occupancy[z] = skipping.brick_max(pixels[None], self.occupancy.shape[1:])[0]
            self._view_cache.clear()
        self.stats.tile_uploads += len(tiles)
        if len(tiles):
            self.lit_valid = False

    # -- skipping what is empty ---------------------------------------------------


    def _block_list(self, cells: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The 8x8-voxel blocks (the compute shaders' work groups) of each slice that hold a cell of
        ``cells`` (slices, cells1, cells2): (offsets (slices + 1,) into blocks, blocks (count, 2) int32
        voxel origins), into the block buffer."""
        f1, f2 = 8 // size[0], 8 // size[1]
        count, c1, c2 = cells.shape
        t1, t2 = -(-c1 // f1), -(-c2 // f2)
        padded = np.zeros((count, t1 * f1, t2 * f2), bool)
        padded[:, :c1, :c2] = cells
        k, b1, b2 = np.nonzero(padded.reshape(count, t1, f1, t2, f2).any(axis=(2, 4)))
        blocks = (np.stack([b1, b2], axis=1) * 8).astype("i4")
        if 8 * max(len(blocks), 1) > self._blocks.size:
            self._blocks.orphan(8 * max(len(blocks), 1))
        if len(blocks):
            self._blocks.write(blocks.tobytes())
        return np.searchsorted(k, np.arange(count + 1)), blocks

    def _cell_list(self, cells: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """The cells of ``cells`` (slices, cells1, cells2) that are set, slice by slice, as int32 voxel
        origins into the block buffer (the gather's work when skipping: exactly the occupied cells,
        ``64 // (size[0] * size[1])`` of them a work group); returns the offsets (slices + 1,) into it."""
        k, c1, c2 = np.nonzero(cells)
        origins = np.stack([c1 * size[0], c2 * size[1]], axis=1).astype("i4")
        if 8 * max(len(origins), 1) > self._blocks.size:
            self._blocks.orphan(8 * max(len(origins), 1))
        if len(origins):
            self._blocks.write(origins.tobytes())
        return np.searchsorted(k, np.arange(cells.shape[0] + 1))

    def reach_share(self) -> float:
        """The share of bricks a skipping light pass gathers: the occupied ones and their neighbours."""
        return float(skipping.dilate(self.occupancy > 0).mean())

    def reach(self) -> np.ndarray:
        """Voxels (nz, ny, nx) whose lit texel can reach an image: the occupied bricks and their
        neighbours.  A skipping light pass computes these exactly and leaves the others (0, 0, 0, 0)."""
        lay = self.layout
        grown = skipping.dilate(self.occupancy > 0)
        return np.repeat(np.repeat(grown, skipping.BRICK, axis=1), skipping.BRICK, axis=2)[:, :lay.ny, :lay.nx]

    # -- light pass: Algorithm 1 ------------------------------------------------
    def _light_buffer(self, size) -> tuple[moderngl.Texture, moderngl.Framebuffer]:
        if size not in self._buffers:
            tex = self.ctx.texture(size, 1, dtype="f4")
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._buffers[size] = (tex, self.ctx.framebuffer(color_attachments=[tex]))
        return self._buffers[size]

    def light_pass(self, settings: LightSettings) -> None:
        """Fill the lit atlas (rgb = light reaching each voxel, a = opacity per voxel length)."""
        if not settings.lit:
            raise ValueError("unlit mode has no light pass (the view pass reads the density)")
        lay, ctx = self.layout, self.ctx
        g = LightGeometry.create((lay.nz, lay.ny, lay.nx), settings)
        buffer, fbo = self._light_buffer(g.size)
        skip = settings.skip_empty
        if skip:        # does it pay?  The gather's voxels and DrawSlice's quads against the whole slices'
            occupied = self.occupancy > 0
            reach = skipping.dilate(occupied)
            cells, cell_size = skipping.cells_along(self.layout, occupied, g.axis)
            runs = skipping.draw_runs(cells)
            skip = skipping.light_skip_pays(float(reach.mean()), len(runs[0]), lay.nx * lay.ny * lay.nz, self.skip_rule)
        self.stats.light_path = "skip" if skip else "whole" if settings.skip_empty else "off"
        if skip:        # what is not gathered stays (0, 0, 0, 0): alpha 0 is every empty voxel's
            cleared = self._lit_fbo if settings.mode == "ms" else self._lit_only_fbo     # only ms writes octaves
            cleared.use()
            cleared.clear(0.0, 0.0, 0.0, 0.0)
            draw_vao, draw_vbo, draw_offsets = self._draw_cells(g, runs, cells.shape[0], cell_size)
            reach_cells, cell_size = skipping.cells_along(self.layout, reach, g.axis)
            whole = np.all(reach_cells, axis=(1, 2))          # slices gathered whole: no list to build and upload
            cell_offsets = self._cell_list(reach_cells & ~whole[:, None, None], cell_size)
            per_group = 64 // (cell_size[0] * cell_size[1])
            self._blocks.bind_to_storage_buffer(0)
            set_uniform(self._gather, "u_cell_shift", tuple(int(c).bit_length() - 1 for c in cell_size))
        fbo.use()
        fbo.viewport = (0, 0, *g.size)
        fbo.clear(1.0, 1.0, 1.0, 1.0)                      # CreateAndFillBuffer(b, c): transmittance 1
        gather, draw = self._gather, self._draw_slice
        common = dict(u_axis=g.axis, u_others=g.others, u_shift=g.shift, u_lo=g.lo, u_scale=g.scale,
                      u_extinction=settings.extinction)
        for prog in (gather, draw):
            for key, v in common.items():
                set_uniform(prog, key, v)
        set_uniform(gather, "u_buffer_size", g.size)
        set_uniform(gather, "u_radius", settings.radius)
        set_uniform(gather, "u_factor", settings.scale_factor())
        set_uniform(gather, "u_color", tuple(settings.color))
        set_uniform(gather, "u_shadows_only", settings.mode == "shadows")
        ms = settings.mode == "ms"
        weights = settings.octave_weights()
        ms_extinction = tuple(weights[i][0] if i < len(weights) else 0.0 for i in range(4))
        ms_scattering = tuple(weights[i][1] if i < len(weights) else 0.0 for i in range(4))
        set_uniform(gather, "u_ms", ms)
        set_uniform(gather, "u_ms_extinction", ms_extinction)
        set_uniform(gather, "u_ms_scattering", ms_scattering)
        set_uniform(gather, "u_octave_count", settings.octaves)
        set_uniform(gather, "u_density", 0)
        set_uniform(gather, "u_light_buffer", 1)
        set_uniform(gather, "u_lit", 0)
        set_uniform(gather, "u_octaves", 1)
        set_uniform(draw, "u_density", 0)
        set_uniform(draw, "u_path", g.path)
        self.density.use(0)
        buffer.use(1)
        self.lit.bind_to_image(0, read=False, write=True)
        self.octaves.bind_to_image(1, read=False, write=True)
        n1, n2 = ((lay.nx, lay.ny, lay.nz)[a] for a in g.others)
        groups = (math.ceil(n1 / 8), math.ceil(n2 / 8), 1)
        set_uniform(gather, "u_block_offset", -1)
        ctx.blend_func = moderngl.ZERO, moderngl.ONE_MINUS_SRC_ALPHA
        drawn = 0
        for s in range(g.count):
            k = g.slice_index(s)
            for prog in (gather, draw):
                set_uniform(prog, "u_slice", k)
                set_uniform(prog, "u_step", float(s))
            if not skip:
                gather.run(*groups)                         # lines 4-10: gather and SetPixelColor
                ctx.memory_barrier()
            else:       # only where the lit texel can reach an image (the transmittance read is the same)
                first, end = int(cell_offsets[k]), int(cell_offsets[k + 1])
                if whole[k]:                                # all of it: the plane, without the list
                    set_uniform(gather, "u_block_offset", -1)
                    gather.run(*groups)
                    ctx.memory_barrier()
                elif end > first:
                    set_uniform(gather, "u_block_offset", first)
                    set_uniform(gather, "u_block_end", end)
                    gather.run(-(-(end - first) // per_group), 1, 1)
                    ctx.memory_barrier()
                first, end = int(draw_offsets[k]), int(draw_offsets[k + 1])
                if end == first:
                    continue                                # an empty slice attenuates nothing
            fbo.use()
            ctx.enable(moderngl.BLEND)
            if not skip:
                self._quad.render()                         # line 11: DrawSlice(b, s)
            else:       # over the buffer texels whose bilinear density can be > 0 (elsewhere alpha is exactly 0)
                draw_vao.render(moderngl.TRIANGLES, vertices=6 * (end - first), first=6 * first)
            ctx.disable(moderngl.BLEND)
            drawn += 1
        if skip:
            draw_vao.release()
            draw_vbo.release()
        ctx.memory_barrier()
        if ms:
            self._sky_pass(settings, ms_extinction, ms_scattering, reach if skip else None)
        self.stats.light_passes += 1
        self.stats.light_slices += drawn
        self.lit_valid = True
        self._partial = settings if skip else None


    def _draw_cells(self, g: LightGeometry, runs: tuple[np.ndarray, ...], slices: int, size: tuple[int, int]):
        """DrawSlice's geometry when skipping: for each slice k, buffer-space quads over the occupied
        cells grown by one cell (a cell past each edge of the slice too): a buffer texel whose bilinear
        density can be > 0 is within one voxel of an occupied one.  One quad per run of such cells along
        the first axis in each row (``runs``, from _draw_runs): all edges are axis-aligned on the cell grid
        of the slice, computed from the same integers where quads meet, so no texel is drawn twice or
        missed.  (vertex array, its buffer, offsets (slices + 1,) in quads by k)."""
        k, lo1, hi1, lo2, hi2 = runs
        steps = (k - g.first) * g.step                     # s: slices between slice k and the light
        corners = np.zeros((len(k), 6, 2))
        for v, (c1, c2) in enumerate([(lo1, lo2), (hi1, lo2), (lo1, hi2), (lo1, hi2), (hi1, lo2), (hi1, hi2)]):
            for j, c in enumerate((c1, c2)):
                texel = (size[j] * c - g.lo[j] + steps * g.shift[j]) * g.scale
                corners[:, v, j] = texel / g.size[j] * 2 - 1
        vbo = self.ctx.buffer(corners.astype("f4").tobytes() if len(k) else bytes(8))
        vao = self.ctx.vertex_array(self._draw_slice, [(vbo, "2f", "in_corner")])
        return vao, vbo, np.searchsorted(k, np.arange(slices + 1))

    def _sky_pass(self, settings: LightSettings, ms_extinction, ms_scattering, reach=None) -> None:
        """The ms mode's sky light into the lit atlas: one column march per axis (kernels/glsl/light_sky.glsl)."""
        lay, sky = self.layout, self._sky
        n = (lay.nx, lay.ny, lay.nz)
        w = settings.sky_weights()
        for k, v in (("u_ms_extinction", ms_extinction), ("u_ms_scattering", ms_scattering), ("u_extinction", settings.extinction),
                     ("u_sky", tuple(settings.albedo * c for c in settings.sky)), ("u_density", 0), ("u_lit", 0),
                     ("u_octave_count", settings.octaves), ("u_fold_sun", settings.isotropic),
                     ("u_sun", tuple(settings.albedo * c for c in settings.color)), ("u_octaves", 1)):
            set_uniform(sky, k, v)
        self.density.use(0)
        self.octaves.use(1)
        self.lit.bind_to_image(0, read=True, write=True)
        axes = [axis for axis in (0, 1, 2) if w[2 * axis] or w[2 * axis + 1]]    # z always: it writes the texel
        axes = axes if 2 in axes else axes + [2]
        for axis in axes:
            others = tuple(a for a in range(3) if a != axis)
            for k, v in (("u_axis", axis), ("u_others", others), ("u_weights", (w[2 * axis], w[2 * axis + 1])),
                         ("u_first", axis == axes[0]), ("u_last", axis == 2)):
                set_uniform(sky, k, v)
            groups = (math.ceil(n[others[0]] / 8), math.ceil(n[others[1]] / 8), 1)
            blocks = None
            if reach is not None:   # only the columns through a voxel whose lit texel can reach an image
                cells, size = skipping.cells_along(self.layout, reach, axis)
                _, blocks = self._block_list(np.any(cells, axis=0)[None], size)
                if not len(blocks):
                    continue
            if blocks is None or 2 * len(blocks) > groups[0] * groups[1]:     # mostly occupied: the whole plane
                set_uniform(sky, "u_block_offset", -1)
                sky.run(*groups)
            else:
                self._blocks.bind_to_storage_buffer(0)
                set_uniform(sky, "u_block_offset", 0)
                sky.run(len(blocks), 1, 1)
            self.ctx.memory_barrier()

    def _volume(self, tex) -> np.ndarray:
        lay = self.layout
        h, w = lay.shape
        flat = np.frombuffer(tex.read(), dtype="f4").reshape(h, w, 4)
        return np.stack([lay.unpack(flat[..., c]) for c in range(4)], axis=-1)

    def _complete(self, complete: bool) -> None:
        if complete and self._partial is not None and self.lit_valid:
            self.light_pass(replace(self._partial, skip_empty=False))

    def lit_volume(self, complete: bool = True) -> np.ndarray:
        """The lit atlas read back as a volume (nz, ny, nx, 4), float32 (ms mode: rgb is the sky's light).
        After a light pass that skipped empty bricks, ``complete`` first redoes it without skipping (a
        read-back is not the fast path); ``complete=False`` reads what the skipping pass wrote."""
        self._complete(complete)
        return self._volume(self.lit)

    def octave_volume(self, complete: bool = True) -> np.ndarray:
        """The ms mode's octave atlas read back as a volume (nz, ny, nx, 4), float32: O_0..O_3."""
        self._complete(complete)
        return self._volume(self.octaves)

    # -- view pass ----------------------------------------------------------------
    def _target(self, size) -> moderngl.Framebuffer:
        if size not in self._targets:
            self._targets[size] = self.ctx.framebuffer(color_attachments=[self.ctx.texture(size, 4, dtype="f4")])
        return self._targets[size]

    def draw_view(self, camera: Camera, size: tuple[int, int], slices: int, settings: LightSettings) -> None:
        """Draw the slices into the bound framebuffer, blending premultiplied colour over what is there."""
        check_view(size, slices)
        w, h = size
        if settings.lit and not self.lit_valid:
            target, viewport = self.ctx.fbo, self.ctx.fbo.viewport
            self.light_pass(settings)          # binds the light buffer: give the caller its target back
            target.use()
            target.viewport = viewport
        lay, ctx = self.layout, self.ctx
        n = (lay.nx, lay.ny, lay.nz)
        eye = np.asarray(camera.eye, float)
        m = major_axis(camera.forward)
        others = [a for a in range(3) if a != m]
        positions = slice_positions(n[m], slices)
        order = np.argsort(-np.abs(positions - eye[m]), kind="stable")      # back to front
        planes = positions[order]
        rect = np.tile(np.array([0, n[others[0]], 0, n[others[1]]]), (slices, 1))
        self.stats.view_path = "off"
        if settings.skip_empty:
            if (m, slices) not in self._view_cache:    # what skipping would draw, counted before it is built
                view = skipping.view_cells(self.layout, self.occupancy, positions, m)
                self._view_cache[m, slices] = view, skipping.view_work(self.layout, view, m)
            (seen, box, whole, cell), (quads, area) = self._view_cache[m, slices]
            skip = skipping.view_skip_pays(area / (slices * n[others[0]] * n[others[1]]), quads,
                                           skipping.fragments(self.layout, camera, size, planes, m), self.skip_rule)
            self.stats.view_path = "skip" if skip else "whole"
            if skip:
                planes, rect = skipping.view_quads(self.layout, planes, m, (seen[order], box[order], whole[order], cell))
        corners = np.zeros((len(planes), 6, 3), dtype="f4")
        square = [(0, 0), (1, 0), (0, 1), (0, 1), (1, 0), (1, 1)]
        for v, (c1, c2) in enumerate(square):
            corners[:, v, m] = planes
            corners[:, v, others[0]] = rect[:, c1]
            corners[:, v, others[1]] = rect[:, 2 + c2]
        ms_phase = settings.mode == "ms" and not settings.isotropic      # isotropic: the sun is in the lit atlas already
        prog = self._views["unlit" if not settings.lit else "single" if settings.mode == "single" else "ms" if ms_phase else "lit"]
        if not len(planes):
            self.stats.view_passes += 1
            return
        vbo = ctx.buffer(corners.tobytes())
        vao = ctx.vertex_array(prog, [(vbo, "3f", "in_position")])
        set_uniform(prog, "u_view_projection", tuple(camera.view_projection(w, h).T.astype("f4").ravel()))
        set_uniform(prog, "u_eye", tuple(float(x) for x in eye))
        set_uniform(prog, "u_axis", m)
        set_uniform(prog, "u_spacing", n[m] / slices)
        set_uniform(prog, "u_light_dir", tuple(settings.direction))
        set_uniform(prog, "u_extinction", settings.extinction)
        set_uniform(prog, "u_volume", 0)
        if ms_phase:
            set_uniform(prog, "u_octaves", 1)
            set_uniform(prog, "u_sun", tuple(settings.albedo * c for c in settings.color))
            cs = [w[2] for w in settings.octave_weights()]
            set_uniform(prog, "u_ms_eccentricity", tuple(cs[i] if i < len(cs) else 0.0 for i in range(4)))
            set_uniform(prog, "u_phase", (settings.phase_g, settings.phase_g2, settings.phase_mix))
            self.octaves.use(1)
        (self.density if not settings.lit else self.lit).use(0)
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA
        vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.BLEND)
        vao.release()
        vbo.release()
        self.stats.view_passes += 1

    def view_pass(self, camera: Camera, size: tuple[int, int], slices: int, settings: LightSettings,
                  background=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Image (H, W, 4) float32 in linear light, row 0 at the top, composited over ``background``."""
        check_view(size, slices)
        w, h = size
        if settings.lit and not self.lit_valid:
            self.light_pass(settings)
        fbo = self._target((w, h))
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        self.draw_view(camera, size, slices, settings)
        return composited(fbo.read(components=4, dtype="f4"), (h, w), background)

    # -- the ray-marched baseline --------------------------------------------------
    def raymarch(self, camera: Camera, size: tuple[int, int], steps: int, shadow_steps: int, settings: LightSettings,
                 background=(0.0, 0.0, 0.0)) -> np.ndarray:
        """What modern engines do instead of slicing: view rays with shadow rays (kernels/glsl/raymarch.glsl)."""
        check_view(size, 1)
        if not (1 <= steps <= 4096 and 1 <= shadow_steps <= 4096):
            raise SettingsError(f"ray-march steps must be 1..4096, got {steps} and {shadow_steps}")
        w, h = size
        right, up, fwd = camera.basis()
        th = math.tan(math.radians(camera.fov_y) / 2)
        prog = self._raymarch
        colour = np.asarray(settings.color) * (1.0 if not settings.lit else settings.albedo)
        for name, value in (("u_eye", tuple(map(float, camera.eye))), ("u_right", tuple(right)), ("u_up", tuple(up)),
                            ("u_forward", tuple(fwd)), ("u_tan_half", (th * w / h, th)), ("u_size", (float(w), float(h))),
                            ("u_near", camera.near), ("u_steps", steps), ("u_shadow_steps", shadow_steps),
                            ("u_light_dir", tuple(settings.direction)), ("u_color", tuple(map(float, colour))),
                            ("u_extinction", settings.extinction), ("u_unlit", not settings.lit),
                            ("u_single", settings.mode == "single"), ("u_density", 0)):
            set_uniform(prog, name, value)
        self.density.use(0)
        fbo = self._target((w, h))
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        self._raymarch_quad.render(moderngl.TRIANGLES)
        return composited(fbo.read(components=4, dtype="f4"), (h, w), background)
