"""``flatcloud sim``: the state file format, images, --init, and refusals that leave nothing behind."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from flatcloud.commands import main
from flatcloud.core.files import read_image
from flatcloud.server.sim.scene import default_scene

SCENE = """
[grid]
size = [33, 17, 6]
[sim]
seed = 3
[probabilities]
p_ext = 0.05
p_hum = 0.05
p_act = 0.01
[wind]
speed = [0, 0.5, 1]
[atlas]
bits = {bits}
"""


@pytest.fixture
def scene_file(tmp_path):
    def make(bits=8):
        path = tmp_path / f"scene{bits}.toml"
        path.write_text(SCENE.format(bits=bits))
        return path
    return make


def test_state_file_holds_the_documented_fields(tmp_path, scene_file, capsys):
    out = tmp_path / "state.npz"
    assert main(["sim", str(scene_file()), "--ticks", "12", "--out", str(out)]) == 0
    assert "tick 12" in capsys.readouterr().out
    with np.load(out) as f:
        assert set(f.files) == {"hum", "act", "cld", "density", "atlas", "tick", "seed"}
        for name in ("hum", "act", "cld"):
            assert f[name].dtype == np.uint8 and f[name].shape == (6, 17, 33) and set(np.unique(f[name])) <= {0, 1}
        assert f["density"].dtype == np.float32 and f["density"].shape == (6, 17, 33)
        assert 0 <= f["density"].min() and f["density"].max() <= 1
        assert f["atlas"].dtype == np.uint8 and f["atlas"].shape == (2 * 17, 3 * 33)
        assert int(f["tick"]) == 12 and int(f["seed"]) == 3
        assert f["cld"].any()


@pytest.mark.parametrize("bits", [8, 16])
def test_opencl_and_numpy_backends_write_the_same_files(tmp_path, scene_file, bits):
    files = {}
    for backend in ("opencl", "numpy"):
        out = tmp_path / f"{backend}.npz"
        assert main(["sim", str(scene_file(bits)), "--ticks", "9", "--out", str(out), "--backend", backend]) == 0
        with np.load(out) as f:
            files[backend] = {k: f[k] for k in f.files}
    for key in ("hum", "act", "cld", "atlas", "tick"):
        assert np.array_equal(files["opencl"][key], files["numpy"][key]), key
    np.testing.assert_allclose(files["opencl"]["density"], files["numpy"]["density"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("bits", [8, 16])
def test_atlas_images_png_and_exr(tmp_path, scene_file, bits):
    state, png, exr = tmp_path / "s.npz", tmp_path / "atlas.png", tmp_path / "atlas.exr"
    assert main(["sim", str(scene_file(bits)), "--ticks", "10", "--out", str(state), "--atlas-out", str(png)]) == 0
    assert main(["sim", str(scene_file(bits)), "--ticks", "10", "--atlas-out", str(exr)]) == 0
    with np.load(state) as f:
        atlas = f["atlas"]
    img = read_image(png)
    assert img.dtype == atlas.dtype and np.array_equal(img[..., 0], atlas)
    lin = read_image(exr)
    np.testing.assert_allclose(lin[..., 0], atlas / float(2**bits - 1), atol=1e-6)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []   # no temporary files left


def test_init_continues_the_automaton_from_a_state(tmp_path, scene_file):
    scene = scene_file()
    a, b, whole = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "whole.npz"
    assert main(["sim", str(scene), "--ticks", "7", "--out", str(a)]) == 0
    assert main(["sim", str(scene), "--init", str(a), "--ticks", "5", "--out", str(b)]) == 0
    assert main(["sim", str(scene), "--ticks", "12", "--out", str(whole)]) == 0
    with np.load(b) as fb, np.load(whole) as fw:
        assert int(fb["tick"]) == 12
        for name in ("hum", "act", "cld"):
            assert np.array_equal(fb[name], fw[name]), name


def test_a_hand_written_init_state_is_simulated(tmp_path, scene_file):
    init = tmp_path / "init.npz"
    cld = np.zeros((6, 17, 33), np.uint8)
    cld[2, 8, 16] = 1
    np.savez(init, hum=np.zeros_like(cld), act=np.zeros_like(cld), cld=cld, tick=np.int64(0))
    out = tmp_path / "out.npz"
    scene = tmp_path / "still.toml"
    scene.write_text('[grid]\nsize = [33, 17, 6]\n[sim]\neffects = ["smoothing"]\n[smoothing]\nradius = 1\nframes = 1\n')
    assert main(["sim", str(scene), "--init", str(init), "--ticks", "3", "--out", str(out)]) == 0
    with np.load(out) as f:
        assert np.array_equal(f["cld"], cld)
        assert f["density"][2, 8, 16] == pytest.approx(1 / 27) and f["density"].sum() == pytest.approx(1.0)


@pytest.mark.parametrize("make_bad, message", [
    (lambda p: np.savez(p, hum=np.zeros((2, 2, 2), np.uint8), act=np.zeros((2, 2, 2), np.uint8), cld=np.zeros((2, 2, 2), np.uint8), tick=0), "shape"),
    (lambda p: np.savez(p, hum=np.zeros((6, 17, 33), np.uint8)), "missing"),
    (lambda p: np.savez(p, hum=np.full((6, 17, 33), 2, np.uint8), act=np.zeros((6, 17, 33), np.uint8), cld=np.zeros((6, 17, 33), np.uint8), tick=0), "only 0 and 1"),
    (lambda p: np.savez(p, hum=np.zeros((6, 17, 33), np.uint8), act=np.zeros((6, 17, 33), np.uint8), cld=np.zeros((6, 17, 33), np.uint8), tick=-4), "tick"),
    (lambda p: open(p, "wb").write(b"not a zip file"), "not a readable"),
], ids=["shape", "missing", "values", "tick", "garbage"])
def test_bad_init_state_is_refused_before_running(tmp_path, scene_file, capsys, make_bad, message):
    bad = tmp_path / "bad.npz"
    make_bad(bad)
    out = tmp_path / "out.npz"
    assert main(["sim", str(scene_file()), "--init", str(bad), "--ticks", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and message in err
    assert not out.exists()


def test_bad_output_paths_are_refused_before_running(tmp_path, capsys):
    assert main(["sim", "--ticks", "2", "--atlas-out", str(tmp_path / "atlas.jpg2")]) == 2
    assert "unsupported image format" in capsys.readouterr().err
    assert main(["sim", "--ticks", "2", "--out", str(tmp_path / "state.txt")]) == 2
    assert list(tmp_path.iterdir()) == []


def test_usage_errors_exit_2(capsys):
    assert main(["sim", "--ticks", "-3"]) == 2          # main returns the code, like every other error
    assert "--ticks" in capsys.readouterr().err


def test_console_entry_point_runs_the_default_scene(tmp_path):
    out = tmp_path / "s.npz"
    proc = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--ticks", "3", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as f:
        assert f["atlas"].shape == default_scene().layout.shape


@pytest.mark.parametrize("argv, says", [
    (["watch", "ws://[::1"], "ws://[::1: not a server address (Invalid IPv6 URL)"),
    (["watch", "ws://127.0.0.1:99999"], "Port out of range"),
    (["render", "ws://[::1", "--out", "x.png"], "not a server address"),
    (["sim", "--ticks", "1", "--out", "/proc/flatcloud-x.npz"], "/proc/flatcloud-x.npz: --out "),
    (["serve", "--nats-signing-key", "origin.key"], "--nats-signing-key goes with --nats URL"),
    (["serve", "--nats", "nats://127.0.0.1:1", "--nats-signing-key", "origin.key"], "origin.key: no such signing key file"),
    (["relay", "--nats", "nats://127.0.0.1:1", "--nats-verify-key", "origin.pub"], "origin.pub: no such verify key file"),
    (["serve", "--fresh"], "--fresh goes with --checkpoint DIR"),
    (["sim", "--ticks", "1", "--resume-key", "none"], "--resume-key goes with --resume DIR"),
])
def test_more_bad_input_is_one_line_and_exit_2(argv, says, tmp_path, monkeypatch, capsys):
    """Issue 19, item 9: these gave tracebacks (exit 1)."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err


@pytest.mark.parametrize("command", [["serve"], ["relay", "--nats", "nats://127.0.0.1:4222"]])
def test_max_viewers_of_zero_is_refused(command, capsys):
    """Issue 19, item 12: --max-viewers 0 was accepted (a server no viewer can join)."""
    assert main([*command, "--max-viewers", "0"]) == 2
    assert "--max-viewers" in capsys.readouterr().err
