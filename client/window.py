"""The window behind ``flatcloud view URL``: an interactive window on a server's weather (GLFW + moderngl).

Controls: left-drag orbits, scroll zooms, W/A/S/D/Q/E fly, arrow keys turn
the light, +/- change the slice count, M cycles the lighting mode, Esc quits.
The frame rate is shown in the window title.

The stream is followed on a background thread (its own asyncio loop); the
render loop takes the newest atlas and uploads only the tiles that changed
since the last frame it drew.  With the cell codec and ``smoothing_on="gl"``
(the default) nothing is uploaded: the network thread decodes and hashes, and
hands each frame's smoothing to the render loop (a
:class:`~flatcloud.client.gl_cell_replica.GLThread`, served once per drawn
frame), which computes it straight into the renderer's density texture.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import TypedDict

import numpy as np

from flatcloud.client.camera import Camera
from flatcloud.client.lighting import MODES, LightSettings
from flatcloud.client.gl_cell_replica import GLCellReplica, GLThread, GLStreamViewer
from flatcloud.client.session import DEFAULT_CODECS, StreamViewer
from flatcloud.core.errors import FlatcloudError, Unreachable
from flatcloud.proto.atlas import AtlasLayout

#: How long the window waits for the first frame before giving up.
STREAM_WAIT_S = 30.0


class _Orbit(TypedDict):
    """The window's camera, as the mouse and keys move it."""

    az: float
    el: float
    dist: float
    target: np.ndarray
    drag: tuple[float, float] | None     # the cursor while the left button is held


class _View(TypedDict):
    settings: LightSettings
    slices: int
    mode: int                            # index into MODES


class NoDisplay(FlatcloudError):
    """No window can be opened here (no display, or no OpenGL 4.3 on it)."""


class LatestAtlas:
    """Latest-only mailbox between the network thread and the render loop."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.layout: AtlasLayout | None = None
        self.atlas: np.ndarray | None = None
        self.tick: int | None = None
        self.dirty: set[int] | None = set()     # None: everything changed
        self.error: BaseException | None = None
        self.ready = threading.Event()

    def publish(self, layout, atlas, tick, tiles) -> None:
        with self.lock:
            if self.layout != layout:
                self.layout, self.dirty = layout, None
            self.atlas = atlas.copy()
            self.tick = tick
            if tiles is None or self.dirty is None:
                self.dirty = None
            else:
                self.dirty |= set(tiles)
        self.ready.set()

    def publish_resident(self, layout, tick) -> None:
        """A frame already computed into the renderer's density texture (the GL replica): nothing to upload."""
        with self.lock:
            self.layout, self.tick = layout, tick
        self.ready.set()

    def take(self):
        with self.lock:
            if self.atlas is None or (self.dirty is not None and not self.dirty):
                return None
            out = (self.atlas, self.tick, None if self.dirty is None else sorted(self.dirty))
            self.dirty = set()
            return out


def follow(url: str, token: str, mailbox: LatestAtlas, stop: threading.Event, codecs=None, gl: GLThread | None = None) -> None:
    async def run():
        codec_list = codecs or DEFAULT_CODECS
        viewer = GLStreamViewer(url, "view", token, codecs=codec_list, gl=gl) if gl is not None else \
            StreamViewer(url, "view", token, codecs=codec_list)
        async with contextlib.aclosing(viewer.updates()) as stream:
            async for u in stream:
                if u.hash_ok and isinstance(viewer.replica, GLCellReplica):
                    mailbox.publish_resident(viewer.replica.layout, u.tick)
                elif u.hash_ok:
                    mailbox.publish(viewer.replica.layout, viewer.replica.atlas, u.tick,
                                    None if u.kind == "keyframe" else u.tiles)
                if stop.is_set():
                    return
    try:
        asyncio.run(run())
    except BaseException as exc:          # reported by the render loop
        mailbox.error = exc
        mailbox.ready.set()


def run_window(url: str, settings: LightSettings, camera_text: str, slices: int | None, size: tuple[int, int],
               background, token: str = "", exit_after: int | None = None, screenshot: str | None = None, codecs=None,
               smoothing_on: str = "gl") -> int:
    import glfw
    import moderngl

    from flatcloud.client.gl_support import GL_REQUIRE
    from flatcloud.client.renderer import Renderer

    glfw.ERROR_REPORTING = "ignore"         # failures are reported below, as errors with a message
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise NoDisplay("flatcloud view needs a display (DISPLAY or WAYLAND_DISPLAY is not set); "
                        "use flatcloud render for headless frames")
    if not glfw.init():
        raise NoDisplay(f"GLFW could not open the display {os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY')}; "
                        "use flatcloud render for headless frames")
    mailbox, stop = LatestAtlas(), threading.Event()
    # GL calls of the cell replica wake this thread as a frame does (the first keyframe needs the context)
    gl = GLThread(wake=mailbox.ready) if smoothing_on == "gl" else None
    net = threading.Thread(target=follow, args=(url, token, mailbox, stop, codecs, gl), daemon=True, name="flatcloud-net")
    try:
        net.start()
        if not mailbox.ready.wait(STREAM_WAIT_S) or mailbox.error is not None:
            if isinstance(mailbox.error, FlatcloudError):
                raise mailbox.error
            raise Unreachable(f"no weather from {url}: {mailbox.error or f'nothing within {STREAM_WAIT_S:g} s'}")
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 4)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        window = glfw.create_window(size[0], size[1], "flatcloud", None, None)
        if not window:
            raise NoDisplay("GLFW could not open an OpenGL 4.3 window on this display")
        glfw.make_context_current(window)
        glfw.swap_interval(0)
        ctx = moderngl.create_context(require=GL_REQUIRE)
        if gl is not None:              # serve the replica's first calls: they make the renderer of its layout
            gl.ctx = ctx
            deadline = time.monotonic() + STREAM_WAIT_S
            while gl.renderer is None and mailbox.layout is None and mailbox.error is None and time.monotonic() < deadline:
                if not gl.run_pending():
                    time.sleep(0.002)
            if mailbox.error is not None:
                raise Unreachable(f"lost the stream from {url}: {mailbox.error}")
            if gl.renderer is not None:
                renderer = gl.renderer
            elif mailbox.layout is not None:
                renderer = gl.renderer_for(mailbox.layout)
            else:                       # woken by the replica's GL calls, but no frame came
                raise Unreachable(f"no weather from {url}: nothing within {STREAM_WAIT_S:g} s")
        else:
            assert mailbox.layout is not None, "ready is set by a frame (with its layout) or by an error, raised above"
            renderer = Renderer(mailbox.layout, ctx)
        layout = renderer.layout
        n = np.array([layout.nx, layout.ny, layout.nz], float)
        start_cam = Camera.parse(camera_text, tuple(n))
        state: _View = {"settings": settings, "slices": slices or int(n.max()), "mode": MODES.index(settings.mode)}
        offset = np.asarray(start_cam.eye) - np.asarray(start_cam.target)
        dist = float(np.linalg.norm(offset))
        orbit: _Orbit = {"az": math.degrees(math.atan2(offset[1], offset[0])), "el": math.degrees(math.asin(offset[2] / dist)),
                 "dist": dist, "target": np.asarray(start_cam.target, float), "drag": None}

        def camera() -> Camera:
            return Camera.orbit(orbit["target"], orbit["dist"], orbit["az"], orbit["el"], start_cam.fov_y)

        def on_scroll(_w, _dx, dy):
            orbit["dist"] = max(1.0, orbit["dist"] * (0.9 if dy > 0 else 1.1))

        def on_button(w, button, action, _mods):
            if button == glfw.MOUSE_BUTTON_LEFT:
                orbit["drag"] = glfw.get_cursor_pos(w) if action == glfw.PRESS else None

        def on_cursor(_w, x, y):
            if orbit["drag"] is not None:
                x0, y0 = orbit["drag"]
                orbit["az"] -= (x - x0) * 0.3
                orbit["el"] = float(np.clip(orbit["el"] + (y - y0) * 0.3, -89, 89))
                orbit["drag"] = (x, y)

        def on_key(w, key, _sc, action, _mods):
            if action not in (glfw.PRESS, glfw.REPEAT):
                return
            st = state["settings"]
            if key == glfw.KEY_ESCAPE:
                glfw.set_window_should_close(w, True)
            elif key in (glfw.KEY_EQUAL, glfw.KEY_KP_ADD):
                state["slices"] = min(4096, state["slices"] * 2)
            elif key in (glfw.KEY_MINUS, glfw.KEY_KP_SUBTRACT):
                state["slices"] = max(2, state["slices"] // 2)
            elif key == glfw.KEY_M:
                state["mode"] = (state["mode"] + 1) % len(MODES)
                state["settings"] = replace(st, mode=MODES[state["mode"]])
                renderer.lit_valid = False
            elif key in (glfw.KEY_LEFT, glfw.KEY_RIGHT, glfw.KEY_UP, glfw.KEY_DOWN):
                d = np.asarray(st.direction)
                az, el = math.atan2(d[1], d[0]), math.asin(np.clip(d[2], -1, 1))
                az += {glfw.KEY_LEFT: -0.1, glfw.KEY_RIGHT: 0.1}.get(key, 0.0)
                el = float(np.clip(el + {glfw.KEY_UP: 0.1, glfw.KEY_DOWN: -0.1}.get(key, 0.0), -1.5, 1.5))
                state["settings"] = replace(st, direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)))
                renderer.lit_valid = False
            else:
                right, up, fwd = camera().basis()
                move = {glfw.KEY_W: fwd, glfw.KEY_S: -fwd, glfw.KEY_D: right, glfw.KEY_A: -right, glfw.KEY_E: up, glfw.KEY_Q: -up}
                if key in move:
                    orbit["target"] = orbit["target"] + move[key] * max(1.0, orbit["dist"] * 0.05)

        glfw.set_scroll_callback(window, on_scroll)
        glfw.set_mouse_button_callback(window, on_button)
        glfw.set_cursor_pos_callback(window, on_cursor)
        glfw.set_key_callback(window, on_key)
        red, green, blue = background
        frames, fps_t, fps_n, tick = 0, time.perf_counter(), 0, None
        while not glfw.window_should_close(window):
            glfw.poll_events()
            if gl is not None:
                gl.run_pending()        # the cell replica's smoothing, into renderer.density
                tick = mailbox.tick
            update = mailbox.take()
            if update is not None:
                atlas, tick, tiles = update
                renderer.upload_atlas(atlas) if tiles is None else renderer.update_tiles(atlas, tiles)
            w, h = glfw.get_framebuffer_size(window)
            ctx.screen.use()
            ctx.screen.viewport = (0, 0, w, h)
            ctx.screen.clear(red, green, blue, 1.0)
            renderer.draw_view(camera(), (w, h), state["slices"], state["settings"])
            if screenshot and exit_after is not None and frames + 1 == exit_after:
                from flatcloud.client.images import save_frame

                pixels = np.frombuffer(ctx.screen.read(components=3, dtype="f4"), "f4").reshape(h, w, 3)[::-1]
                save_frame(Path(screenshot), np.concatenate([pixels, np.ones((h, w, 1), "f4")], -1))
            glfw.swap_buffers(window)
            frames += 1
            fps_n += 1
            now = time.perf_counter()
            if now - fps_t >= 0.5:
                glfw.set_window_title(window, f"flatcloud  tick {tick}  {fps_n / (now - fps_t):.1f} fps  "
                                              f"{state['slices']} slices  {state['settings'].mode}")
                fps_t, fps_n = now, 0
            if exit_after is not None and frames >= exit_after:
                break
            if mailbox.error is not None:
                if isinstance(mailbox.error, FlatcloudError):
                    raise mailbox.error
                raise Unreachable(f"lost the stream from {url}: {mailbox.error}")
        return 0
    finally:
        stop.set()
        if gl is not None:
            gl.close()                  # the network thread, if waiting on a GL call, is released
        glfw.terminate()
