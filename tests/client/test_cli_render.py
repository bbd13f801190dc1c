"""``flatcloud render`` from each kind of source, with the files it promises."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from flatcloud.commands import main
from flatcloud.client.reference import render_twin as ref
from flatcloud.client.lighting import LightSettings
from flatcloud.core.files import read_image
from flatcloud.proto.atlas import AtlasLayout
from helpers import start_daemon

SCENE = "[grid]\nsize = [24, 20, 10]\n[sim]\nseed = 2\ntick_hz = 50\n[[ellipsoids]]\ncenter = [12, 10, 4]\nradii = [8, 7, 3]\np_ext = 0.001\np_hum = 0.3\np_act = 0.02\n"


@pytest.fixture
def scene(tmp_path):
    p = tmp_path / "scene.toml"
    p.write_text(SCENE)
    return p


def test_render_a_state_file_with_its_lit_volume(tmp_path, scene, capsys):
    state = tmp_path / "state.npz"
    assert main(["sim", str(scene), "--ticks", "30", "--out", str(state)]) == 0
    out, lit = tmp_path / "frame.png", tmp_path / "lit.npz"
    assert main(["render", str(state), "--out", str(out), "--size", "64x48", "--lit-out", str(lit), "--radius", "2",
                 "--light", "0.2,0.5,0.8", "--extinction", "3"]) == 0
    img = read_image(out)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    with np.load(state) as s, np.load(lit) as f:
        layout = AtlasLayout(24, 20, 10)
        density = layout.unpack(s["atlas"]) / 255.0
        assert f["lit"].shape == (10, 20, 24, 4) and f["lit"].dtype == np.float32 and int(f["tick"]) == 30
        want = ref.light_pass(density, LightSettings(direction=(0.2, 0.5, 0.8), extinction=3.0, radius=2))
        np.testing.assert_allclose(f["lit"], want, atol=2e-5)
    assert "tick 30" in capsys.readouterr().out


def test_render_frames_of_a_scene_as_exr(tmp_path, scene):
    out = tmp_path / "f.exr"
    assert main(["render", str(scene), "--ticks", "20", "--frames", "3", "--out", str(out), "--size", "32x32", "--mode", "single"]) == 0
    frames = [read_image(tmp_path / f"f_{i:04d}.exr") for i in range(3)]
    assert all(f.shape == (32, 32, 4) and f.dtype == np.float32 for f in frames)
    assert all(np.isfinite(f).all() for f in frames)
    assert not np.array_equal(frames[0], frames[2])          # the weather moved
    assert frames[0][..., 3].max() > 0.1                     # linear, with coverage in alpha


def test_render_a_server_stream(tmp_path, scene):
    server, (port,) = start_daemon(tmp_path, str(scene), "--port", "0")
    try:
        url = f"ws://127.0.0.1:{port}"
        proc = subprocess.run([sys.executable, "-m", "flatcloud", "render", url, "--frames", "4", "--out", str(tmp_path / "s.png"),
                               "--size", "40x30", "--camera", "orbit:30,30"], capture_output=True, text=True, timeout=120)
        lapse = subprocess.run([sys.executable, "-m", "flatcloud", "render", url, "--frames", "3", "--every", "4", "--video",
                                str(tmp_path / "s.webp"), "--size", "40x30"], capture_output=True, text=True, timeout=120)
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr
    ticks = [int(line.split()[1].rstrip(":")) for line in proc.stdout.splitlines() if line.startswith("tick")]
    assert len(ticks) == 4 and ticks == sorted(ticks) and len(set(ticks)) == 4
    assert all((tmp_path / f"s_{i:04d}.png").exists() for i in range(4))
    assert lapse.returncode == 0, lapse.stderr
    ticks = [int(line.split()[1].rstrip(":")) for line in lapse.stdout.splitlines() if line.startswith("tick")]
    assert len(ticks) == 3 and all(b - a >= 4 for a, b in zip(ticks, ticks[1:])) and (tmp_path / "s.webp").stat().st_size > 0


@pytest.mark.parametrize("args, what", [
    (["--size", "0x10"], "image size"),
    (["--size", "big"], "--size"),
    (["--camera", "left"], "camera 'left'"),
    (["--radius", "0", "--normalisation", "paper"], "undefined for r = 0"),
    (["--light", "0,0,0"], "not all 0"),
    (["--albedo", "2"], "> 1 would add light"),
    (["--frames", "0"], "--frames"),
])
def test_bad_render_arguments_are_refused(tmp_path, scene, capsys, args, what):
    out = tmp_path / "x.png"
    code = main(["render", str(scene), "--out", str(out), *args])
    assert code == 2 and what in capsys.readouterr().err
    assert not out.exists()


def test_unknown_source_and_output_kinds(tmp_path, capsys):
    assert main(["render", "weather.txt", "--out", str(tmp_path / "x.png")]) == 2
    assert "SOURCE must be" in capsys.readouterr().err
    assert main(["render", "s.npz", "--out", str(tmp_path / "x.bmp")]) == 2
    assert "unsupported image format" in capsys.readouterr().err


def test_view_window_under_xvfb(tmp_path, scene):
    """The interactive viewer in a real window (needs Xvfb: apt-get install xvfb)."""
    import shutil

    if shutil.which("xvfb-run") is None:
        pytest.skip("xvfb-run is not installed; the windowed viewer needs an X display")
    server, (port,) = start_daemon(tmp_path, str(scene), "--port", "0")
    try:
        shot = tmp_path / "window.png"
        proc = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 800x600x24", sys.executable, "-m", "flatcloud", "view",
                               f"ws://127.0.0.1:{port}", "--exit-after", "10", "--screenshot", str(shot),
                               "--size", "320x240", "--camera", "orbit:-40,30,0.8"], capture_output=True, text=True, timeout=120)
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr
    img = read_image(shot)
    assert img.shape == (240, 320, 3)
    sky = img[0, 0].astype(int)
    assert (np.abs(img.astype(int) - sky).sum(axis=-1) > 30).mean() > 0.01    # a cloud in the window, not just sky


def test_a_time_lapse_of_a_scene_as_animated_webp(tmp_path, scene, capsys):
    """--video alone: no images, one looping animated WebP of --frames frames --every ticks apart, each the image
    --out would have written."""
    from PIL import Image

    video, out = tmp_path / "weather.webp", tmp_path / "f.png"
    assert main(["render", str(scene), "--ticks", "10", "--frames", "4", "--every", "5", "--video", str(video), "--size", "40x30",
                 "--fps", "8"]) == 0
    said = capsys.readouterr().out
    assert [int(line.split()[1].rstrip(":")) for line in said.splitlines() if line.startswith("tick")] == [10, 15, 20, 25]
    assert "time-lapse: " in said and not list(tmp_path.glob("*.png"))
    with Image.open(video) as im:
        assert im.format == "WEBP" and im.n_frames == 4 and im.size == (40, 30) and im.info["loop"] == 0
        im.seek(3)
        last = np.asarray(im.convert("RGB"), dtype=np.float64)
    assert main(["render", str(scene), "--ticks", "25", "--out", str(out), "--size", "40x30"]) == 0
    still = read_image(out)[..., :3].astype(np.float64)
    assert np.abs(last - still).mean() < 3.0                  # the same frame, through WebP's lossy coding


@pytest.mark.parametrize("args, what", [
    ([], "give --out FILE"),
    (["--video", "x.gif"], "--video writes .webp or .mp4"),
    (["--video", "x.webp", "--every", "0"], "--every"),
])
def test_bad_time_lapse_arguments_are_refused(tmp_path, scene, capsys, args, what):
    code = main(["render", str(scene), *[str(tmp_path / a) if a.startswith("x.") else a for a in args]])
    assert code == 2 and what in capsys.readouterr().err
    assert not list(tmp_path.glob("x.*"))


def test_a_time_lapse_as_h264_mp4(tmp_path, scene, capsys):
    av = pytest.importorskip("av", reason="PyAV (the video extra) is not installed")
    video = tmp_path / "weather.mp4"
    assert main(["render", str(scene), "--frames", "5", "--every", "2", "--video", str(video), "--size", "41x31", "--fps", "10"]) == 0
    with av.open(str(video)) as f:
        stream = f.streams.video[0]
        frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(stream)]
        assert stream.codec_context.name == "h264" and stream.average_rate == 10
    assert len(frames) == 5 and frames[0].shape == (32, 42, 3)      # odd sides made even for 4:2:0


def test_named_cameras_stand_where_their_table_says(tmp_path, scene, capsys):
    from flatcloud.client.camera import CAMERA_PRESETS, Camera
    from flatcloud.client.lighting import SettingsError

    n = (256, 256, 32)
    ground, flight = Camera.parse("ground", n), Camera.parse("flight", n)
    assert ground.eye[2] < 0.05 * n[2] and ground.forward[1] > 0.9 and 0 < ground.forward[2] < 0.2   # low, toward the horizon
    assert flight.eye[2] > n[2] and flight.forward[2] < 0                                          # above the deck, looking down
    assert np.allclose(ground.eye, np.multiply(CAMERA_PRESETS["ground"][0], n)) and ground.fov_y == CAMERA_PRESETS["ground"][2]
    with pytest.raises(SettingsError, match="use ground, flight, orbit"):
        Camera.parse("sideways", n)
    for name in CAMERA_PRESETS:
        out = tmp_path / f"{name}.png"
        assert main(["render", str(scene), "--ticks", "20", "--camera", name, "--out", str(out), "--size", "48x32"]) == 0
        image = read_image(out)
        assert image.std() > 0, f"{name}: a flat image"
