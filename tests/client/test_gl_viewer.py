"""The cell codec's GL replica (client/gl_cell_replica.py): exact against the server at every frame, straight into the
renderer's density texture, nothing shown from a replica that failed its hash, GL work kept on the GL thread, and
``render`` of a live cells stream drawing the very frames the atlas codec gives."""

from __future__ import annotations

import subprocess
import sys
import threading
from dataclasses import replace

import numpy as np
import pytest

from flatcloud.client.camera import Camera
from flatcloud.client.gl_cell_replica import GLCellReplica, GLClosed, GLThread
from flatcloud.client.lighting import LightSettings
from flatcloud.client.renderer import Renderer
from flatcloud.core.files import read_image
from flatcloud.proto import messages
from flatcloud.proto.smoothing import SmoothingKernel
from flatcloud.server.sim.scene import load_scene
from helpers import Room, offline_atlases, small_scene, start_daemon, summary


def density_of(replica: GLCellReplica) -> np.ndarray:
    return np.frombuffer(replica.renderer.density.read(), "f4").reshape(replica.layout.shape)


def normalised(atlas: np.ndarray, layout) -> np.ndarray:
    return (atlas.astype(np.float32) / np.float32(layout.max_value)).astype("f4")


def gl_viewer(room: Room, gl, period: int = 1) -> GLCellReplica:
    first, scene = [e for e in room.timeline if e[0] <= room.sim.tick][-1]
    rep = GLCellReplica(scene.layout, summary(scene), GLThread(gl))
    room.viewers.append([rep, first, period, 0, 0])
    return rep


@pytest.mark.parametrize("kw", [
    dict(),                                                       # gaussian r1 f2 (make_scene's)
    dict(radius=2, frames=3, kernel=SmoothingKernel.BOX),
    dict(frames=2, spread=3),
    dict(bits=16, spread=2),
    dict(smoothing=False),
], ids=["gaussian", "box", "spread", "16bit-spread", "none"])
def test_the_gl_replica_is_exact_at_every_frame_and_in_the_density_texture(gl, kw):
    smoothing_on = kw.pop("smoothing", True)
    scene = small_scene(size=(20, 14, 6), **kw)
    if not smoothing_on:
        from flatcloud.server.sim.scene import Effect

        scene = replace(scene, effects=frozenset(scene.effects) - {Effect.SMOOTHING})
    room = Room(scene)
    viewers = [gl_viewer(room, gl)]                 # from tick 0
    for t in range(14):
        if t == 5:
            viewers.append(gl_viewer(room, gl))     # joins late: a keyframe mid-stream (spread state included)
            viewers.append(gl_viewer(room, gl, period=3))   # multi-step deltas
        room.tick()                                 # asserts hash_ok and the truth's atlas for every viewer
        for rep in viewers:
            if rep.valid:
                np.testing.assert_array_equal(density_of(rep), normalised(room.truth[rep.tick], rep.layout))
    assert all(v[4] > 0 for v in room.viewers)


def test_the_gl_replica_follows_a_smoothing_change_mid_stream(gl):
    scene = small_scene(size=(20, 14, 6))
    room = Room(scene)
    rep = gl_viewer(room, gl)
    for t in range(12):
        if t == 4:
            room.change(replace(room.sim.scene, smoothing=replace(room.sim.scene.smoothing, radius=2, frames=3)))
        if t == 8:
            room.change(replace(room.sim.scene, smoothing=replace(room.sim.scene.smoothing, spread=2)))
        room.tick()
        np.testing.assert_array_equal(density_of(rep), normalised(room.truth[rep.tick], rep.layout))
    assert room.viewers[0][3] == 1                  # one keyframe: the restarts were followed from the deltas


def test_a_hash_failure_shows_nothing_and_only_a_keyframe_recovers(gl):
    scene = small_scene(size=(20, 14, 6))
    room = Room(scene)
    rep = gl_viewer(room, gl)
    for _ in range(4):
        room.tick()
    good_tick, good = rep.tick, room.truth[rep.tick]
    room.viewers.clear()                            # the test feeds it from here
    room.sim.step()
    room.push()
    frame = messages.decode(room.encoder.frame_for(rep.tick).data)
    assert isinstance(frame, messages.CellDelta)
    bad = replace(frame, atlas_hash=bytes(16))
    applied = rep.apply(bad)
    assert not applied.hash_ok and not rep.valid
    assert rep.tick == good_tick and np.array_equal(rep.atlas, good)
    np.testing.assert_array_equal(density_of(rep), normalised(good, rep.layout))     # the last good atlas, not the bad one
    with pytest.raises(ValueError):
        rep.apply(frame)                            # invalid: no delta applies, only a keyframe
    key = messages.decode(room.encoder.frame_for(None).data)
    assert isinstance(key, messages.CellKeyframe) and rep.apply(key).hash_ok
    np.testing.assert_array_equal(density_of(rep), normalised(room.truth[key.tick], rep.layout))


def test_gl_work_from_another_thread_runs_on_the_gl_thread(gl):
    scene = small_scene(size=(20, 14, 6))
    room = Room(scene)
    gl_thread = GLThread(gl)
    rep = GLCellReplica(scene.layout, summary(scene), gl_thread)
    frames, results = [], []
    for _ in range(4):
        room.tick()
        frames.append(messages.decode(room.encoder.frame_for(frames[-1].tick if frames else None).data))
    ran_on = []
    real_call = gl_thread.call

    def traced(fn):
        return real_call(lambda: (ran_on.append(threading.get_ident()), fn())[1])
    gl_thread.call = traced

    def network():
        results.extend(rep.apply(f).hash_ok for f in frames)
    worker = threading.Thread(target=network)
    worker.start()
    while worker.is_alive():
        gl_thread.run_pending()
        worker.join(0.001)
    gl_thread.run_pending()
    assert results == [True] * 4 and rep.tick == frames[-1].tick
    assert ran_on and set(ran_on) == {threading.get_ident()}
    np.testing.assert_array_equal(rep.atlas, room.truth[rep.tick])
    gl_thread.close()                               # a closed GL thread refuses, it does not hang
    out = []
    worker = threading.Thread(target=lambda: out.append(pytest.raises(GLClosed, rep.apply, frames[0])))
    worker.start()
    worker.join(30)
    assert out and not rep.valid


SCENE = "[grid]\nsize = [24, 20, 10]\n[sim]\nseed = 2\ntick_hz = 50\n[[ellipsoids]]\ncenter = [12, 10, 4]\nradii = [8, 7, 3]\np_ext = 0.001\np_hum = 0.3\np_act = 0.02\n"
VIEW = ["--size", "40x30", "--camera", "orbit:30,30", "--light", "0.3,0.4,0.8", "--albedo", "0.9", "--extinction", "3"]


@pytest.mark.parametrize("smoothing", ["", "[smoothing]\nradius = 0\nframes = 1\n"], ids=["default", "radius0"])
def test_render_of_a_cells_stream_on_the_gpu_draws_the_atlas_codecs_frames(tmp_path, gl, smoothing):
    # radius 0, frames 1: the window whose GL quantisation llvmpipe aborted on (AVX-512 hosts) before mul_wide
    path = tmp_path / "scene.toml"
    path.write_text(SCENE + smoothing)
    server, (port,) = start_daemon(tmp_path, str(path), "--port", "0")
    runs = {}
    try:
        url = f"ws://127.0.0.1:{port}"
        for name, flags in (("gl", ["--codec", "cells", "--smoothing-on", "gl"]), ("atlas", ["--codec", "atlas"])):
            proc = subprocess.run([sys.executable, "-m", "flatcloud", "render", url, "--frames", "4", "--out", str(tmp_path / f"{name}.png"),
                                   *VIEW, *flags], capture_output=True, text=True, timeout=180)
            assert proc.returncode == 0, proc.stderr
            assert "hash mismatch" not in proc.stderr
            runs[name] = [int(line.split()[1].rstrip(":")) for line in proc.stdout.splitlines() if line.startswith("tick")]
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert all(len(t) == 4 and t == sorted(t) for t in runs.values())
    # Each frame is the image of the server's atlas at its tick, drawn by the atlas codec's path (an upload):
    # so both runs draw the same frame wherever they reach the same tick.
    scene = load_scene(path)
    truth = offline_atlases(scene, max(max(t) for t in runs.values()))
    renderer = Renderer(scene.layout, gl)
    settings = LightSettings(direction=(0.3, 0.4, 0.8), albedo=0.9, extinction=3.0)
    camera = Camera.parse("orbit:30,30", (scene.nx, scene.ny, scene.nz))
    from flatcloud.client.images import save_frame
    from flatcloud.client.lighting import major_axis
    from flatcloud.commands.render import DEFAULT_BACKGROUND

    slices = (scene.nx, scene.ny, scene.nz)[major_axis(camera.forward)]
    for name, ticks in runs.items():
        for i, tick in enumerate(ticks):
            renderer.upload_atlas(truth[tick])
            want = tmp_path / f"want_{name}_{i}.png"
            save_frame(want, renderer.view_pass(camera, (40, 30), slices, settings, DEFAULT_BACKGROUND))
            got = read_image(tmp_path / f"{name}_{i:04d}.png")
            assert np.array_equal(got, read_image(want)), f"{name} frame {i} (tick {tick}) differs from the atlas's"


@pytest.mark.parametrize("smoothing_on", ["gl", "numpy"])
def test_view_window_of_a_cells_stream(tmp_path, smoothing_on):
    """The window with the cell codec, smoothing on the GPU (GL calls served by the render loop) or in NumPy."""
    import shutil

    if shutil.which("xvfb-run") is None:
        pytest.skip("xvfb-run is not installed; the windowed viewer needs an X display")
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    server, (port,) = start_daemon(tmp_path, str(path), "--port", "0")
    try:
        shot = tmp_path / "window.png"
        proc = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 800x600x24", sys.executable, "-m", "flatcloud", "view",
                               f"ws://127.0.0.1:{port}", "--exit-after", "10", "--screenshot", str(shot), "--codec", "cells",
                               "--smoothing-on", smoothing_on, "--size", "320x240", "--camera", "orbit:-40,30,0.8"],
                              capture_output=True, text=True, timeout=120)
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert "hash mismatch" not in proc.stderr
    img = read_image(shot)
    sky = img[0, 0].astype(int)
    assert (np.abs(img.astype(int) - sky).sum(axis=-1) > 30).mean() > 0.01    # a cloud in the window, not just sky


def test_a_stream_whose_gl_smoothing_goes_wrong_asks_for_a_keyframe_and_shows_nothing_of_it(tmp_path, gl, monkeypatch):
    """A live cells stream into a GLStreamViewer; one plane is corrupted on its way to the GPU (the density texture
    really gets the wrong atlas): the hash fails, the last good density is back before anything could draw, the
    viewer asks for a keyframe, and the next frame is that keyframe, exact."""
    import asyncio

    from flatcloud.client import gl_smoothing
    from flatcloud.client.gl_cell_replica import GLStreamViewer

    real_push, pushes = gl_smoothing.GLSmoothing.push, []

    def push(self, cld, tick):
        pushes.append(tick)
        if len(pushes) == 3:
            cld = np.array(cld, copy=True)
            cld.reshape(-1)[cld.size // 2] ^= np.uint32(1 << 5)     # one cloud cell flipped, mid-volume
        return real_push(self, cld, tick)
    monkeypatch.setattr(gl_smoothing.GLSmoothing, "push", push)
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    server, (port,) = start_daemon(tmp_path, str(path), "--port", "0")
    seen = []                       # (update, density after it, replica's atlas)

    async def follow():
        viewer = GLStreamViewer(f"ws://127.0.0.1:{port}", "test", codecs=(messages.Codec.CELLS,), gl=GLThread(gl))
        stream = viewer.updates()
        try:
            while len(seen) < 8:
                u = await asyncio.wait_for(stream.__anext__(), 60)
                seen.append((u, density_of(viewer.replica), viewer.replica.atlas.copy()))
        finally:
            await stream.aclose()
        return viewer
    try:
        viewer = asyncio.run(follow())
    finally:
        server.terminate()
        server.wait(timeout=30)
    failed = [i for i, (u, _, _) in enumerate(seen) if not u.hash_ok]
    assert len(failed) == 1 and viewer.resyncs == 1
    i = failed[0]
    assert 0 < i < len(seen) - 1
    u, density, atlas = seen[i]
    np.testing.assert_array_equal(density, normalised(seen[i - 1][2], viewer.replica.layout))   # the last good one
    assert seen[i + 1][0].kind == "keyframe" and seen[i + 1][0].hash_ok
    truth = offline_atlases(load_scene(path), max(u.tick for u, _, _ in seen))
    for u, density, atlas in seen:
        if u.hash_ok:
            np.testing.assert_array_equal(atlas, truth[u.tick])
            np.testing.assert_array_equal(density, normalised(truth[u.tick], viewer.replica.layout))


# -- a GL driver whose compiler crashes: the guard's child takes the crash, the replica smooths in NumPy ---------

@pytest.fixture
def crashing_pass(monkeypatch, tmp_path):
    """Make the guard's child abort on the given GL smoothing pass (verdicts in a fresh folder)."""
    from flatcloud.core import probes

    monkeypatch.setenv(probes.CACHE_ENV, str(tmp_path / "verdicts"))

    def crash(spec: str) -> None:
        monkeypatch.setenv(probes.FAULT_ENV, spec)
    yield crash
    probes.close_workers()


def test_a_smoothing_pass_the_driver_crashes_on_is_refused_in_one_line(gl, crashing_pass):
    from flatcloud.client.gl_guard import GLUnusable
    from flatcloud.client.gl_smoothing import GLSmoothing
    from flatcloud.proto.atlas import AtlasLayout
    from flatcloud.proto.smoothing import Smoothing

    crashing_pass("smoothing.glsl+PASS_Z_ATLAS")
    with pytest.raises(GLUnusable) as err:
        GLSmoothing(gl, AtlasLayout(70, 3, 1), Smoothing(0, 1, SmoothingKernel.BOX))
    text = str(err.value)
    assert "\n" not in text and "PASS_Z_ATLAS" in text and "SIGABRT" in text and "LLVM ERROR" in text


def test_the_gl_replica_falls_back_to_numpy_smoothing_exactly_when_a_pass_crashes(gl, crashing_pass):
    crashing_pass("smoothing.glsl+PASS_Z_ATLAS")
    room = Room(small_scene(size=(20, 14, 6)))
    rep = gl_viewer(room, gl)
    for _ in range(6):
        room.tick()                                 # asserts hash_ok and the truth's atlas at every frame
        np.testing.assert_array_equal(density_of(rep), normalised(room.truth[rep.tick], rep.layout))
    assert rep.fallback is not None and "PASS_Z_ATLAS" in rep.fallback and rep.gls is None
    assert room.viewers[0][3] == 1                  # the first keyframe applied in NumPy; deltas since


def test_a_pass_that_crashes_after_a_smoothing_change_costs_one_frame_and_a_keyframe(gl, crashing_pass):
    crashing_pass("smoothing.glsl+PASS_BLEND")      # spread smoothing's blend: only after the change
    room = Room(small_scene(size=(20, 14, 6)))
    rep = gl_viewer(room, gl)
    for _ in range(3):
        room.tick()
    assert rep.fallback is None
    room.change(replace(room.sim.scene, smoothing=replace(room.sim.scene.smoothing, spread=2)))
    room.viewers.clear()                            # the test feeds it from here
    room.sim.step()
    room.push()
    frame = messages.decode(room.encoder.frame_for(rep.tick).data)
    rep.scene_update(room.timeline[-1][0], summary(room.timeline[-1][1]))
    with pytest.raises(messages.ProtocolError, match="NumPy"):
        rep.apply(frame)                            # the session asks for a keyframe on this
    assert not rep.valid and rep.fallback is not None
    key = messages.decode(room.encoder.frame_for(None).data)
    assert isinstance(key, messages.CellKeyframe) and rep.apply(key).hash_ok
    np.testing.assert_array_equal(density_of(rep), normalised(room.truth[key.tick], rep.layout))
    for _ in range(3):                              # and deltas apply in NumPy from there
        room.sim.step()
        room.push()
        delta = messages.decode(room.encoder.frame_for(rep.tick).data)
        assert isinstance(delta, messages.CellDelta) and rep.apply(delta).hash_ok
        np.testing.assert_array_equal(density_of(rep), normalised(room.truth[rep.tick], rep.layout))
