"""``flatcloud render SOURCE --out FILE``: headless frames of a cloud, through EGL.

SOURCE is a server URL (``ws://``: frames follow the stream; after a delta
only the changed tiles are uploaded), a scene file (``.toml``: simulated here
for ``--ticks`` ticks, then one tick per further frame) or a state file
(``.npz`` from ``sim``/``watch``: its atlas).  PNG/TIFF frames are sRGB
8-bit; EXR frames are linear float RGBA (alpha = cloud coverage).
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from pathlib import Path

import numpy as np

from flatcloud.files import OutputError, check_image_path, write_image

DEFAULT_BACKGROUND = (0.35, 0.55, 0.85)


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise OutputError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise OutputError(f"--size must look like 512x512, got {text!r}") from None
    return w, h


def add_light_arguments(p) -> None:
    """Lighting and view flags shared by ``render``, ``view`` and the benchmarks."""
    from flatcloud.client.lighting import MODES, NORMALISATIONS, LightSettings as L   # the defaults' one home

    light = ",".join(f"{x:g}" for x in L.direction)
    p.add_argument("--light", default=light, help=f"direction toward the light, X,Y,Z (default {light})")
    p.add_argument("--mode", default=L.mode, choices=MODES,
                   help=f"lighting: unlit (no light pass), shadows, forward (Algorithm 1), single (+ phase toward the eye); default {L.mode}")
    p.add_argument("--normalisation", default=L.normalisation, choices=NORMALISATIONS,
                   help=f"gather normalisation: normalised or the paper's a*e/(4 pi^2 r^2) (default {L.normalisation})")
    p.add_argument("--radius", type=int, default=L.radius, help=f"gather radius r in light-buffer texels (default {L.radius})")
    p.add_argument("--albedo", type=float, default=L.albedo, help=f"scattering coefficient a (default {L.albedo:g})")
    p.add_argument("--extinction", type=float, default=L.extinction, help=f"extinction e per unit density per voxel (default {L.extinction:g})")
    p.add_argument("--light-scale", type=float, default=L.light_scale, help=f"light-buffer texels per voxel (default {L.light_scale:g})")
    p.add_argument("--slices", type=int, help="view slices (default: one per voxel layer of the stack drawn)")
    p.add_argument("--camera", default="orbit:-60,20", help="orbit:AZ,EL[,DIST[,FOV]] or EX,EY,EZ:TX,TY,TZ[:FOV] (default orbit:-60,20)")
    p.add_argument("--size", default="512x512", help="image size WxH (default 512x512)")
    p.add_argument("--background", default=",".join(map(str, DEFAULT_BACKGROUND)), help="sky colour R,G,B, linear")


def add_arguments(p) -> None:
    p.add_argument("source", help="ws://host:port, a scene .toml or a state .npz")
    p.add_argument("--out", required=True, help="image file (.png/.tif sRGB 8-bit, .exr linear); several frames get _0000, _0001, ...")
    p.add_argument("--frames", type=int, default=1, help="frames to render (default 1)")
    p.add_argument("--ticks", type=int, default=0, help="scene source: ticks to simulate before the first frame (default 0)")
    p.add_argument("--lit-out", metavar="LIT.npz", help="also write the last frame's lit volume, float32 (nz, ny, nx, 4)")
    p.add_argument("--token", default="", help="access token for a server source")
    add_light_arguments(p)
    p.set_defaults(run=run)


def settings_from(args):
    from flatcloud.client.lighting import LightSettings

    return LightSettings(direction=_floats(args.light, 3, "--light"), albedo=args.albedo, extinction=args.extinction,
                         radius=args.radius, normalisation=args.normalisation, mode=args.mode, light_scale=args.light_scale)


def frame_paths(out: str, frames: int) -> list[Path]:
    path = check_image_path(out)
    if frames == 1:
        return [path]
    return [path.with_name(f"{path.stem}_{i:04d}{path.suffix}") for i in range(frames)]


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
    from flatcloud.files import atomic_write

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, lit=lit.astype(np.float32), tick=np.int64(-1 if tick is None else tick))

    atomic_write(path, write)


# -- sources: each yields (tick, atlas, changed tiles or None for all) --------------

def _state_frames(path: str, frames: int):
    from flatcloud.server.state import load_state_atlas

    layout, atlas, tick = load_state_atlas(path)     # StateError: checked from the headers before reading
    yield layout
    for _ in range(frames):
        yield tick, atlas, None


def _scene_frames(path: str, frames: int, ticks: int):
    from flatcloud.server.pipeline import Pipeline
    from flatcloud.server.scene import load_scene

    scene = load_scene(path)
    yield scene.layout
    pipe = Pipeline(scene)
    pipe.step(ticks)
    for i in range(frames):
        if i:
            pipe.step()
        yield pipe.tick, pipe.atlas(), None


def _stream_frames(url: str, frames: int, token: str):
    """Frames as the server streams them; blocks the calling thread (runs its own event loop)."""
    from flatcloud.client.session import StreamViewer

    viewer = StreamViewer(url, "render", token)
    loop = asyncio.new_event_loop()
    stream = viewer.updates()
    try:
        def next_update():
            while True:
                u = loop.run_until_complete(stream.__anext__())
                if u.hash_ok:
                    return u
        first = next_update()
        yield viewer.replica.layout
        yield first.tick, viewer.replica.atlas, None
        for _ in range(frames - 1):
            u = next_update()
            yield u.tick, viewer.replica.atlas, (None if u.kind == "keyframe" else u.tiles)
    finally:
        with contextlib.suppress(Exception):
            loop.run_until_complete(stream.aclose())
        loop.close()


def run(args) -> int:
    from flatcloud.client.camera import Camera
    from flatcloud.client.render_twin import opacity
    from flatcloud.client.renderer import Renderer

    from flatcloud.client.renderer import check_view

    settings = settings_from(args)
    size = _size(args.size)
    check_view(size, args.slices or 1)
    background = _floats(args.background, 3, "--background")
    if args.frames < 1:
        raise OutputError(f"--frames must be >= 1, got {args.frames}")
    paths = frame_paths(args.out, args.frames)
    if args.lit_out and not args.lit_out.endswith(".npz"):
        raise OutputError(f"{args.lit_out}: the lit volume is written as .npz")
    src = args.source
    if src.startswith(("ws://", "wss://")):
        frames = _stream_frames(src, args.frames, args.token)
    elif src.endswith(".toml"):
        frames = _scene_frames(src, args.frames, args.ticks)
    elif src.endswith(".npz"):
        frames = _state_frames(src, args.frames)
    else:
        raise OutputError(f"{src}: SOURCE must be a ws:// URL, a .toml scene or a .npz state file")
    layout = next(frames)
    camera = Camera.parse(args.camera, (layout.nx, layout.ny, layout.nz))
    renderer = Renderer(layout)
    from flatcloud.client.lighting import major_axis

    slices = args.slices or (layout.nx, layout.ny, layout.nz)[major_axis(camera.forward)]
    tick = None
    for path, (tick, atlas, tiles) in zip(paths, frames):
        if tiles is None:
            renderer.upload_atlas(atlas)
        else:
            renderer.update_tiles(atlas, tiles)
        image = renderer.view_pass(camera, size, slices, settings, background)
        save_frame(path, image)
        print(f"tick {tick}: {path}", flush=True)
    if args.lit_out:
        if settings.lit:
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


def add_view_arguments(p) -> None:
    p.add_argument("url", help="server address, e.g. ws://127.0.0.1:8765")
    p.add_argument("--token", default="", help="access token, if the server asks for one")
    p.add_argument("--exit-after", type=int, help="close after this many frames (scripts, tests)")
    p.add_argument("--screenshot", help="with --exit-after: save the last frame (.png/.exr)")
    add_light_arguments(p)
    p.set_defaults(run=run_view, size="1024x768")


def run_view(args) -> int:
    from flatcloud.client.window import run_window

    if args.screenshot:
        check_image_path(args.screenshot)
    return run_window(args.url, settings_from(args), args.camera, args.slices, _size(args.size),
                      _floats(args.background, 3, "--background"), args.token, args.exit_after, args.screenshot)
