"""``flatcloud render SOURCE --out FILE``: headless frames of a cloud, through EGL.

SOURCE is a server URL (``ws://``: frames follow the stream; after a delta
only the changed tiles are uploaded), a scene file (``.toml``: simulated here
for ``--ticks`` ticks, then one tick per further frame) or a state file
(``.npz`` from ``sim``/``watch``: its atlas).  PNG/TIFF frames are sRGB
8-bit; EXR frames are linear float RGBA (alpha = cloud coverage).  The
sources are in :mod:`flatcloud.commands.frames`, the renderer in
:mod:`flatcloud.client.renderer`.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from flatcloud.client.lighting import DEFAULT_SKY
from flatcloud.commands import args as a
from flatcloud.commands.watch import add_codec_argument, codecs_of
from flatcloud.core.errors import BadInput

#: The sky behind the cloud; in the ms mode also the light it gets from the sky (client/lighting.py).
DEFAULT_BACKGROUND = DEFAULT_SKY
#: The most frames one run renders (each is a file).
MAX_FRAMES = 100_000
#: Extinction per unit density per voxel above this makes every non-empty voxel opaque
#: (exp(-1e4 * 2^-16) < 0.9): larger values add nothing but overflow.
MAX_EXTINCTION = 1e4


def _floats(text: str, n: int, what: str, lo: float | None = None) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) and (lo is None or v >= lo) for v in vals):
        bound = f" >= {lo}" if lo is not None else ""
        raise BadInput(f"{what} must be {n} comma-separated finite numbers{bound}, got {text!r}")
    return vals


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise BadInput(f"--size must look like 512x512, got {text!r}") from None
    return w, h


def add_light_arguments(p) -> None:
    """Lighting and view flags shared by ``render`` and ``view``."""
    from flatcloud.client.lighting import MAX_OCTAVES, MODES, NORMALISATIONS, SKY_DIRECTIONS, LightSettings as L   # the defaults' one home

    light = ",".join(f"{x:g}" for x in L.direction)
    welcome = "the light a ws:// server announces in its Welcome, else "
    p.add_argument("--light", help=f"direction toward the light, X,Y,Z (default: {welcome}{light})")
    p.add_argument("--mode", default=L.mode, choices=MODES,
                   help=f"lighting: unlit (no light pass), shadows, forward (Algorithm 1), single (+ phase toward the eye), "
                        f"ms (multiple-scattering octaves, sky light, Henyey–Greenstein phase); default {L.mode}")
    p.add_argument("--normalisation", default=L.normalisation, choices=NORMALISATIONS,
                   help=f"gather normalisation: normalised or the paper's a*e/(4 pi^2 r^2) (default {L.normalisation})")
    p.add_argument("--radius", type=a.integer(0, 64), default=L.radius, help=f"gather radius r in light-buffer texels, 0..64 (default {L.radius})")
    p.add_argument("--albedo", type=a.real(0), help=f"scattering coefficient a (default: {welcome}{L.albedo:g})")
    p.add_argument("--extinction", type=a.real(0, MAX_EXTINCTION),
                   help=f"extinction e per unit density per voxel, 0..{MAX_EXTINCTION:g} (default: {welcome}{L.extinction:g})")
    p.add_argument("--light-scale", type=a.real(0.125, 8), default=L.light_scale,
                   help=f"light-buffer texels per voxel, 0.125..8 (default {L.light_scale:g})")
    ms = p.add_argument_group("the ms mode", "multiple scattering (Wrenninge et al. 2013 octaves), sky light and phase")
    ms.add_argument("--octaves", type=a.integer(1, MAX_OCTAVES), default=L.octaves, help=f"octaves N, 1..{MAX_OCTAVES} (default {L.octaves})")
    ms.add_argument("--ms-a", type=a.real(0, 1, lo_open=True), default=L.ms_a, help=f"extinction of octave i scaled by a^i, (0, 1] (default {L.ms_a:g})")
    ms.add_argument("--ms-b", type=a.real(0, 1), default=L.ms_b, help=f"scattering of octave i scaled by b^i, 0..1 (default {L.ms_b:g})")
    ms.add_argument("--ms-c", type=a.real(0, 1), default=L.ms_c, help=f"phase eccentricity of octave i scaled by c^i, 0..1 (default {L.ms_c:g})")
    ms.add_argument("--phase-g", type=a.real(-0.95, 0.95), default=L.phase_g,
                    help=f"Henyey–Greenstein eccentricity g, -0.95..0.95 (default {L.phase_g:g}: isotropic)")
    ms.add_argument("--phase-g2", type=a.real(-0.95, 0.95), default=L.phase_g2, help=f"second lobe's eccentricity (default {L.phase_g2:g})")
    ms.add_argument("--phase-mix", type=a.real(0, 1), default=L.phase_mix, help=f"weight of the second lobe, 0..1 (default {L.phase_mix:g})")
    ms.add_argument("--sky", help="sky radiance lighting the cloud, R,G,B linear (default: the --background colour; 0,0,0 for none)")
    ms.add_argument("--sky-directions", default=L.sky_directions, choices=SKY_DIRECTIONS,
                    help=f"directions the sky light is gathered from: vertical (up and down) or axes (all six) (default {L.sky_directions})")
    p.add_argument("--slices", type=a.integer(1), help="view slices, >= 1 (default: one per voxel layer of the stack drawn)")
    p.add_argument("--camera", default="orbit:-60,20", help="ground (at the grid's edge, looking at the horizon), flight (above the "
                   "deck), orbit:AZ,EL[,DIST[,FOV]] or EX,EY,EZ:TX,TY,TZ[:FOV] (default orbit:-60,20)")
    p.add_argument("--size", default="512x512", help="image size WxH (default 512x512)")
    p.add_argument("--background", default=",".join(map(str, DEFAULT_BACKGROUND)), help="sky colour R,G,B, linear")


def add_smoothing_argument(p) -> None:
    """``--smoothing-on``, shared by ``render`` and ``view``."""
    p.add_argument("--smoothing-on", choices=("gl", "numpy"), default="gl",
                   help="cell codec: smooth on the GPU (gl: compute shaders writing the renderer's density texture, "
                        "no upload) or in NumPy (then only the changed tiles are uploaded); default gl")


def add_arguments(p) -> None:
    p.add_argument("source", help="ws://host:port (several, comma-separated: fail over between them), a recording .mcap, a scene .toml "
                                  "or a state .npz")
    p.add_argument("--out", help="image file (.png/.tif sRGB 8-bit, .exr linear); several frames get _0000, _0001, ... "
                                 "(optional with --video)")
    p.add_argument("--video", metavar="FILE.webp|FILE.mp4", help="also (or only) write the frames as a time-lapse: an animated WebP "
                   "that loops, or an H.264 MP4 (the 'video' extra, PyAV)")
    p.add_argument("--fps", type=a.real(0, 120, lo_open=True), default=12.0, help="--video: frames a second (default 12)")
    p.add_argument("--frames", type=a.integer(1, MAX_FRAMES), default=1, help="frames to render (default 1)")
    p.add_argument("--every", type=a.integer(1, a.MAX_TICKS), default=1, metavar="K",
                   help="ticks between frames (default 1: every tick); a stream source's frames at least K ticks apart")
    p.add_argument("--ticks", type=a.ticks, default=0, help="scene source: ticks to simulate before the first frame; recording: ticks "
                                                           "after --at (default 0)")
    p.add_argument("--at", type=a.ticks, metavar="TICK", help="recording source: the first frame's tick (default the first recorded)")
    p.add_argument("--lit-out", metavar="LIT.npz", help="also write the last frame's lit volume, float32 (nz, ny, nx, 4) "
                                                        "(ms mode: rgb is the light with an isotropic phase, sky and octaves summed)")
    p.add_argument("--token", default="", help="access token for a server source")
    p.add_argument("--path-trace", metavar="SPP", type=a.integer(1, 1 << 16),
                   help="render with the path tracer instead (Mitsuba 3 volpath, the 'pathtrace' extra): the same density, "
                        "sun, sky (--background), camera and albedo, SPP samples per pixel; a reference for the light model")
    p.add_argument("--no-reconnect", action="store_true", help="server source: exit (code 3) when the connection fails instead of retrying")
    add_codec_argument(p)
    add_smoothing_argument(p)
    add_light_arguments(p)


def settings_from(args, light=None):
    """The flags' light; where --light, --albedo or --extinction is not given, ``light`` (a server's
    ``Welcome.scene.light``) fills it, and without one the defaults of ``LightSettings``."""
    from flatcloud.client.lighting import LightSettings as L

    sky = _floats(args.sky, 3, "--sky", lo=0.0) if args.sky is not None else background_from(args)
    direction = _floats(args.light, 3, "--light") if args.light is not None else light.direction if light is not None else L.direction
    albedo = args.albedo if args.albedo is not None else light.albedo if light is not None else L.albedo
    extinction = args.extinction if args.extinction is not None else light.extinction if light is not None else L.extinction
    return L(direction=direction, albedo=albedo, extinction=extinction,
                         radius=args.radius, normalisation=args.normalisation, mode=args.mode, light_scale=args.light_scale,
                         octaves=args.octaves, ms_a=args.ms_a, ms_b=args.ms_b, ms_c=args.ms_c, phase_g=args.phase_g,
                         phase_g2=args.phase_g2, phase_mix=args.phase_mix, sky=sky, sky_directions=args.sky_directions)


def background_from(args) -> tuple[float, ...]:
    return _floats(args.background, 3, "--background", lo=0.0)


def frame_paths(out: str, frames: int) -> list[Path]:
    from flatcloud.core.files import check_image_path

    path = check_image_path(out)
    paths = [path] if frames == 1 else [path.with_name(f"{path.stem}_{i:04d}{path.suffix}") for i in range(frames)]
    for p in paths:
        a.writable(str(p), "--out")
    return paths


def run(args) -> int:
    from flatcloud.commands import frames as sources
    from flatcloud.client.camera import Camera
    from flatcloud.client.images import save_frame, save_lit
    from flatcloud.client.lighting import major_axis
    from flatcloud.client.reference.render_twin import opacity
    from flatcloud.client.gl_support import check_view, create_headless_context
    from flatcloud.client.renderer import Renderer

    settings = settings_from(args)
    if args.path_trace:
        from flatcloud.core.errors import require_extra

        require_extra("pathtrace", "mitsuba")
    size = _size(args.size)
    check_view(size, args.slices or 1)
    background = background_from(args)
    if args.out is None and args.video is None:
        raise BadInput("give --out FILE (images) or --video FILE.webp|FILE.mp4 (a time-lapse), or both")
    paths = frame_paths(args.out, args.frames) if args.out else [None] * args.frames
    video = None
    if args.video:
        from flatcloud.client.images import Timelapse

        if Path(args.video).suffix.lower() not in Timelapse.SUFFIXES:
            raise BadInput(f"{args.video}: --video writes {' or '.join(Timelapse.SUFFIXES)} (an animated WebP or an H.264 MP4)")
        a.writable(args.video, "--video")
        video = Timelapse(args.video, args.fps)
        if video.mp4:
            from flatcloud.core.errors import require_extra

            require_extra("video", "av")
    if args.lit_out and not args.lit_out.endswith(".npz"):
        raise BadInput(f"{args.lit_out}: the lit volume is written as .npz")
    a.writable(args.lit_out, "--lit-out")
    src = args.source
    if args.at is not None and not src.endswith(".mcap"):
        raise BadInput("--at goes with a recording source (FILE.mcap)")
    gl = None
    if src.startswith(("ws://", "wss://")):
        a.server_urls(src)                      # every address a URL before a context is made
        if getattr(args, "smoothing_on", "gl") == "gl":        # cell-codec frames smoothed into the renderer's texture
            from flatcloud.client.gl_cell_replica import GLThread

            gl = GLThread(create_headless_context())

        def welcomed(welcome) -> None:           # the flags not given take the server's light
            nonlocal settings
            settings = settings_from(args, welcome.scene.light if welcome is not None else None)

        frames = sources.stream_frames(src, args.frames, args.token, reconnect=not args.no_reconnect, codecs=codecs_of(args),
                                       on_welcome=welcomed, gl=gl, every=args.every)
    elif src.endswith(".mcap"):
        frames = sources.recording_frames(src, args.frames, args.at, args.ticks, args.every)
    elif src.endswith(".toml"):
        frames = sources.scene_frames(src, args.frames, args.ticks, args.every)
    elif src.endswith(".npz"):
        frames = sources.state_frames(src, args.frames)
    else:
        raise BadInput(f"{src}: SOURCE must be a ws:// URL, a .mcap recording, a .toml scene or a .npz state file")
    try:
        layout = next(frames)
        camera = Camera.parse(args.camera, (layout.nx, layout.ny, layout.nz))
        renderer = gl.renderer_for(layout) if gl is not None else Renderer(layout)
        slices = args.slices or (layout.nx, layout.ny, layout.nz)[major_axis(camera.forward)]
        check_view(size, slices)
        tick = None
        for path, (tick, atlas, tiles) in zip(paths, frames):
            if tiles is None:
                renderer.upload_atlas(atlas)
            else:
                renderer.update_tiles(atlas, tiles)
            if args.path_trace:
                from flatcloud.client.reference import pathtrace

                density = layout.unpack(atlas).astype(np.float64) / layout.max_value
                image = pathtrace.render(density, camera, size, settings, background, spp=args.path_trace)
            else:
                image = renderer.view_pass(camera, size, slices, settings, background)
            if path is not None:
                save_frame(path, image)
            if video is not None:
                video.add(image)
            print(f"tick {tick}: {path if path is not None else 'time-lapse frame'}", flush=True)
    finally:
        frames.close()          # a stream source ends its connection and event loop here
    if video is not None:
        video.write()
        print(f"time-lapse: {args.video} ({len(video.frames)} frames at {args.fps:g} fps)")
    if args.lit_out:
        if settings.mode == "ms":          # the light at each voxel with an isotropic phase, the octaves summed
            from flatcloud.client.reference.render_twin import combined

            lit = combined(renderer.lit_volume(), renderer.octave_volume(), settings)
        elif settings.lit:
            lit = renderer.lit_volume()
        else:
            d = layout.unpack(np.frombuffer(renderer.density.read(), "f4").reshape(layout.shape))
            lit = np.concatenate([np.ones(d.shape + (3,)), opacity(d, settings.extinction)[..., None]], axis=-1)
        save_lit(args.lit_out, lit, tick)
        print(f"lit volume: {args.lit_out}")
    err = renderer.ctx.error
    if err != "GL_NO_ERROR":
        print(f"flatcloud: error: OpenGL reported {err}", file=sys.stderr)
        return 1
    return 0
