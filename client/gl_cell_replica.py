"""The cell codec's replica with its smoothing on the GPU: what ``view`` and ``render`` draw from.

Theory of operation
-------------------
:class:`GLCellReplica` is :class:`~flatcloud.client.cell_replica.CellReplica`
(same frame checks, same weather timeline, same step walk) whose smoothing
history is a :class:`~flatcloud.client.gl_smoothing.GLSmoothing` writing
straight into the renderer's density texture, so nothing is re-uploaded:

* a CellKeyframe's history (proto's ``history_from_keyframe``) is loaded into
  the GPU (:meth:`GLSmoothing.load`);
* a CellDelta's steps are all decoded first (on the calling thread, every
  size checked before anything is decompressed), then pushed in one go, with
  a history restart where the scene changed the smoothing;
* the integer atlas is read back and its BLAKE2b-128 checked against the
  frame's, as the NumPy replica does.  On a mismatch (or any failure once the
  GPU was touched) the density texture is rewritten with the last good atlas
  before the call returns, so nothing from a failed replica is ever drawn;
  the replica is then invalid and only a keyframe (which rewrites every
  texel) brings it back.

Threads: GL calls must run on the thread that owns the context.  All of them
go through a :class:`GLThread`: called from that thread they run at once
(``render``: the stream's event loop runs on the GL thread between frames);
called from another (``view``: the network thread) they are queued, and the
calling thread waits until the GL thread runs them in :meth:`GLThread.run_pending`
(once per drawn frame).  So the network thread decodes and hashes, the GL
thread only smooths and reads back.

:class:`GLStreamViewer` is the :class:`~flatcloud.client.session.StreamViewer`
that builds these replicas for cell-codec connections (the atlas codec keeps
its :class:`~flatcloud.client.replica.AtlasReplica`, uploaded as before).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import CancelledError, Future
from typing import Any

import numpy as np

from flatcloud.client.cell_replica import CellReplica, Step
from flatcloud.client.gl_guard import GLUnusable
from flatcloud.client.replica import Applied
from flatcloud.client.session import StreamViewer
from flatcloud.proto import cells
from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.cell_stream import StepRule
from flatcloud.proto.smoothing import SmoothingHistory

log = logging.getLogger("flatcloud.client")

class GLClosed(RuntimeError):
    """The GL thread stopped serving calls (the window closed)."""


class GLThread:
    """Runs GL work on the thread that owns the context (the one that created this object).

    ``ctx`` may be given later (``view`` opens its window once the Welcome
    came); :meth:`renderer_for` makes (and keeps) the renderer of a layout on
    that context.  ``wake``, if given, is set whenever a call is queued.
    """

    def __init__(self, ctx=None, wake: threading.Event | None = None) -> None:
        self.ctx = ctx
        self.owner = threading.get_ident()
        self.wake = wake
        self.renderer: Any = None
        self._tiles: tuple[int, ...] = ()
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._closed = False

    def call(self, fn: Callable[[], Any]) -> Any:
        if threading.get_ident() == self.owner:
            return fn()
        fut: Future = Future()
        with self._lock:
            if self._closed:
                raise GLClosed("the GL thread is closed")
            self._calls.put((fn, fut))
        if self.wake is not None:
            self.wake.set()
        try:
            return fut.result()
        except CancelledError:
            raise GLClosed("the GL thread closed before running the call") from None

    def run_pending(self) -> int:
        """Run the queued calls (on the GL thread); returns how many ran."""
        n = 0
        while True:
            try:
                fn, fut = self._calls.get_nowait()
            except queue.Empty:
                return n
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn())
                except BaseException as exc:       # handed to the caller's thread
                    fut.set_exception(exc)
            n += 1

    def close(self) -> None:
        """Serve no more calls; the waiting ones fail with :class:`GLClosed`."""
        with self._lock:
            self._closed = True
        while True:
            try:
                _, fut = self._calls.get_nowait()
            except queue.Empty:
                return
            fut.cancel()

    def renderer_for(self, layout: AtlasLayout):
        """The renderer of ``layout`` on this context, made on first use (GL thread only)."""
        from flatcloud.client.renderer import Renderer

        if self.renderer is None or self.renderer.layout != layout:
            if self.ctx is None:
                raise GLClosed("no GL context yet")
            self.renderer = Renderer(layout, self.ctx)
        return self.renderer


class GLCellReplica(CellReplica):
    """A cell replica smoothing into the renderer's density texture (``gl.renderer_for(layout).density``)."""

    def __init__(self, layout: AtlasLayout, scene: messages.SceneSummary, gl: GLThread) -> None:
        super().__init__(layout, scene)
        self.gl = gl
        self.gls: Any = None                # the GLSmoothing, made on the GL thread by the first keyframe
        self.renderer: Any = None
        #: why the smoothing runs in NumPy instead (the GL driver cannot run one of its programs), or None
        self.fallback: str | None = None

    # -- the GPU side (GL thread only) ---------------------------------------------
    def _smoothing(self):
        from flatcloud.client.gl_smoothing import GLSmoothing

        if self.gls is None:
            self.renderer = self.gl.renderer_for(self.layout)
            self.gls = GLSmoothing(self.gl.ctx, self.layout, None, density=self.renderer.density)
        return self.gls

    def _tell_renderer(self, tiles: tuple[int, ...]) -> None:
        """Slices of the density texture written on the GPU: the renderer recomputes their occupancy (for
        skipping empty bricks) and relights."""
        if tiles:
            self.renderer.tiles_changed(tiles)

    def _restore(self) -> None:
        """The density of the last good atlas (zeros before any), drawn until a keyframe applies (which rewrites
        every texel: GLSmoothing's restart), so the upload does not leave the two textures disagreeing."""
        if self.renderer is not None:
            self.renderer.upload_atlas(self.atlas)

    def release(self) -> None:
        def free():
            if self.gls is not None:
                self.gls.release()
                self.gls = None
        self.gl.call(free)

    # -- CellReplica's smoothing hooks -----------------------------------------------
    # The history a frame yields is a job for the GL thread (a keyframe's NumPy history to load, or a delta's
    # decoded steps); compute_atlas runs it, reads the atlas back and takes the changed-tile flags in ONE call,
    # so a network thread waits for the GL thread once per frame.
    # Where the GL driver cannot run a smoothing program (GLUnusable: its compiler crashed in the guard's
    # child), the replica falls back to the NumPy smoothing for good, logged once, and uploads each atlas
    # into the renderer's density texture itself; the frame that found it out still applies if it was a
    # keyframe (its NumPy history is at hand), else it fails and the keyframe it asks for mends it.
    def history_of_keyframe(self, rule: StepRule, key: cells.CellKeyframe, tick: int):
        return ("load", super().history_of_keyframe(rule, key, tick))     # NumPy: the spread snapshots' sums, once

    def walk(self, steps: Iterable[Step]):
        if self.fallback is not None:
            base = self.history             # ("load" | "numpy", the NumPy history) since the fallback
            self.history = base[1] if isinstance(base, tuple) and isinstance(base[1], SmoothingHistory) else base
            try:
                return ("numpy", super().walk(steps))
            finally:
                self.history = base
        return ("walk", list(steps))        # every step decoded (or refused) before the GPU is touched

    def _fall_back(self, exc: Exception) -> None:
        self.fallback = str(exc)
        log.warning("GL smoothing unusable, smoothing in NumPy instead: %s", exc)
        if self.gls is not None:
            self.gls.release()
            self.gls = None

    def _numpy_atlas(self, history: SmoothingHistory, keyframe: bool) -> np.ndarray:
        """The NumPy fallback (on the GL thread): the atlas, uploaded into the renderer's density texture."""
        atlas = history.atlas(self.layout)
        self.renderer = self.gl.renderer_for(self.layout)
        self._tiles = tuple(range(self.layout.nz)) if keyframe else super().changed_tiles(atlas)
        self.renderer.update_tiles(atlas, self._tiles)
        return atlas

    def compute_atlas(self, history) -> np.ndarray:
        kind, job = history

        def run():
            if kind == "numpy":
                return self._numpy_atlas(job, keyframe=False)
            if self.fallback is not None:
                if kind == "load":
                    return self._numpy_atlas(job, keyframe=True)
                raise messages.ProtocolError(messages.ErrorCode.BAD_FRAME, "the GL smoothing fell back to NumPy after this delta was walked")
            try:
                gls = self._smoothing()
                if kind == "load":
                    gls.load(job)
                else:
                    for s in job:
                        if s.restart:
                            gls.configure(s.rule.smoothing, s.base, s.tick)
                        gls.push(s.plane, s.tick + 1)
            except GLUnusable as exc:
                self._fall_back(exc)
                if kind == "load":
                    return self._numpy_atlas(job, keyframe=True)
                raise messages.ProtocolError(messages.ErrorCode.BAD_FRAME, f"the GL smoothing is unusable ({exc}); "
                                      "smoothing in NumPy from the next keyframe") from None
            atlas = gls.atlas()
            self._tiles = gls.changed_tiles()
            self._tell_renderer(self._tiles)
            return atlas
        return self.gl.call(run)

    def changed_tiles(self, atlas: np.ndarray) -> tuple[int, ...]:
        return self._tiles

    def apply(self, frame: messages.CellKeyframe | messages.CellDelta) -> Applied:
        try:
            applied = super().apply(frame)
        except GLClosed:
            self.valid = False
            raise
        except BaseException:
            self.valid = False              # the GPU may hold half of this frame: only a keyframe rewrites it all
            if self.gls is not None or self.fallback is not None:
                self.gl.call(self._restore)
            raise
        if not applied.hash_ok:
            self.gl.call(self._restore)
        return applied


class GLStreamViewer(StreamViewer):
    """A StreamViewer whose cell-codec replicas smooth on ``gl``'s GPU (:class:`GLCellReplica`)."""

    def __init__(self, *args, gl: GLThread, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gl = gl

    def _welcomed(self, welcome: messages.Welcome, ws, session) -> None:
        old = self.replica
        super()._welcomed(welcome, ws, session)
        if isinstance(old, GLCellReplica) and old is not self.replica:
            old.release()
        if welcome.codec is messages.Codec.CELLS:
            self.replica = GLCellReplica(welcome.scene.layout, welcome.scene, self.gl)
