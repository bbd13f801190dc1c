"""CLI corpus: every command over bad inputs exits with the README's code, a message and no traceback, and writes nothing.

Exit codes: 1 failure, 2 bad input, 3 could not connect or refused by the server.
Most cases run in-process through ``main([...])``; the ones about a live
server or about what a whole process prints run ``python -m flatcloud``.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from flatcloud.commands import main
from helpers import start_daemon

SCENE = """
[grid]
size = [33, 17, 6]
[sim]
seed = 3
[wind]
speed = [0, 0.5, 1]
"""
VIEWER = "viewer-token-0123456789"
ADMIN = "admin-token-0123456789abcdef"


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SCENE)
    return str(path)


def refused(capsys, argv, code, what=None):
    """Run ``flatcloud argv`` in-process; assert its exit code, a message naming ``what``, no traceback."""
    assert main(argv) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "error" in err
    if what is not None:
        assert what in err, err
    return err


@pytest.mark.parametrize("argv, what", [
    (["sim", "--ticks", "10^20"], "--ticks"),
    (["sim", "--ticks", "100000000000000000000"], "--ticks"),
    (["sim", "--ticks", "-1"], "--ticks"),
    (["sim", "--ticks", "5", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["serve", "--port", "70000"], "--port"),
    (["serve", "--port", "-1"], "--port"),
    (["serve", "--max-viewers", "-1"], "--max-viewers"),
    (["serve", "--ticks", "-5"], "--ticks"),
    (["serve", "--max-per-ip", "0"], "--max-per-ip"),
    (["serve", "--zstd-level", "99"], "--zstd-level"),
    (["serve", "--ops-port", "123456"], "--ops-port"),
    (["serve", "--codecs", "jpeg"], "--codecs"),
    (["serve", "--wait-viewers", "-1"], "--wait-viewers"),
    (["serve", "--wait-timeout", "0"], "--wait-timeout"),
    (["watch", "ws://127.0.0.1:1", "--codec", "png"], "--codec"),
    (["watch", "ws://127.0.0.1:1", "--ticks", "1e30"], "--ticks"),
    (["render", "x.toml", "--out", "x.png", "--slices", "0"], "--slices"),
    (["render", "x.toml", "--out", "x.png", "--frames", "0"], "--frames"),
    (["render", "x.toml", "--out", "x.png", "--radius", "-1"], "--radius"),
    (["render", "x.toml", "--out", "x.png", "--extinction", "1e300"], "--extinction"),
    (["render", "x.toml", "--out", "x.png", "--albedo", "nan"], "--albedo"),
    (["render", "x.toml", "--out", "x.png", "--light-scale", "inf"], "--light-scale"),
    (["view", "ws://127.0.0.1:1", "--exit-after", "0"], "--exit-after"),
    (["demo", "--ticks", "0"], "--ticks"),
    (["bench", "sim", "--sizes", "64,big"], "--sizes"),
    (["bench", "sim", "--sizes", "256x32"], "NXxNYxNZ"),
    (["bench", "sim", "--sizes", "4096x4096x4096"], "over the limit"),
    (["bench", "sim", "--sizes", "64x0x32"], "--sizes"),
    (["bench", "sim", "--ticks", "0"], "--ticks"),
    (["bench", "render", "--repeats", "0"], "--repeats"),
    (["bench", "stream", "--levels", "1,99"], "--levels"),
    (["bench", "soak", "--minutes", "nan"], "--minutes"),
    (["bench", "accuracy", "--repeats", "-1"], "--repeats"),
])
def test_out_of_range_flags_are_usage_errors(capsys, argv, what):
    refused(capsys, argv, 2, what)


def test_grid_sizes_are_cube_sides_or_three_sides():
    from flatcloud.commands.args import grid_label, grid_sizes

    parse = grid_sizes(2, 4096, 512**3)
    assert parse("64, 256x256x32,8×4×2") == [(64, 64, 64), (256, 256, 32), (8, 4, 2)]
    assert [grid_label(s) for s in parse("64,256x256x32")] == ["64³", "256×256×32"]


@pytest.mark.parametrize("flag, value, what", [
    ("--background", "nan,0,0", "--background"),
    ("--background", "-1,0,0", "--background"),
    ("--light", "inf,0,1", "--light"),
    ("--light", "1,2", "--light"),
    ("--size", "0x10", "image size"),
])
def test_bad_render_values_are_refused_before_any_work(tmp_path, scene, capsys, flag, value, what):
    out = tmp_path / "x.png"
    refused(capsys, ["render", scene, "--out", str(out), flag, value], 2, what)
    assert not out.exists()


def test_sim_checks_every_output_path_before_simulating(tmp_path, scene, capsys):
    folder = tmp_path / "atlas.png"
    folder.mkdir()
    ok = tmp_path / "ok.npz"
    refused(capsys, ["sim", scene, "--ticks", "3", "--out", str(ok), "--atlas-out", str(folder)], 2, "is a directory")
    assert not ok.exists()
    blocker = tmp_path / "file"
    blocker.write_text("")
    refused(capsys, ["sim", scene, "--ticks", "3", "--out", str(blocker / "x.npz")], 2, "not a directory")
    refused(capsys, ["sim", scene, "--ticks", "3", "--checkpoint", str(blocker)], 2, "must be a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["atlas.png", "file", "scene.toml"]


def test_serve_refuses_bad_paths_as_bad_input_not_cannot_listen(tmp_path, capsys):
    refused(capsys, ["serve", "--port", "0", "--port-file", str(tmp_path)], 2, "--port-file")
    afile = tmp_path / "checkpoints"
    afile.write_text("not a directory")
    refused(capsys, ["serve", "--port", "0", "--checkpoint", str(afile)], 2, "--checkpoint")


def state_file(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return str(path)


def test_render_refuses_broken_state_files(tmp_path, capsys):
    good = state_file(tmp_path / "good.npz", atlas=np.zeros((8, 12), np.uint8), density=np.zeros((2, 4, 6), np.float32))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(open(good, "rb").read()[:100])
    plain = tmp_path / "plain.npz"
    with open(plain, "wb") as f:
        np.save(f, np.zeros((2, 4, 6), np.float32))
    cases = {       # the messages of server/sim/state.py's header checks (nothing is read before them)
        str(truncated): "not a readable .npz",
        str(plain): "a state file is an .npz",
        state_file(tmp_path / "flat.npz", atlas=np.zeros((8, 12), np.uint8), density=np.zeros(48, np.float32)): "3-D",
        state_file(tmp_path / "empty.npz", atlas=np.zeros((0, 0), np.uint8), density=np.zeros((0, 4, 6), np.float32)): "grid limits",
        state_file(tmp_path / "floats.npz", atlas=np.zeros((8, 12), np.float64), density=np.zeros((2, 4, 6), np.float32)): "uint8",
        state_file(tmp_path / "noatlas.npz", density=np.zeros((2, 4, 6), np.float32)): "atlas: missing",
        str(tmp_path / "missing.npz"): "no such file",
    }
    for source, what in cases.items():
        out = tmp_path / "x.png"
        refused(capsys, ["render", source, "--out", str(out)], 2, what)
        assert not out.exists()


def test_closed_port_without_reconnecting_is_exit_3(capsys):
    refused(capsys, ["watch", "ws://127.0.0.1:1", "--no-reconnect"], 3, "cannot reach")
    refused(capsys, ["render", "ws://127.0.0.1:1", "--out", "never.png", "--no-reconnect"], 3, "cannot reach")


def test_control_refuses_bad_input_and_unreachable_servers(tmp_path, capsys):
    token = tmp_path / "admin.txt"
    token.write_text(ADMIN + "\n")
    refused(capsys, ["control", "ws://127.0.0.1:1", '{"wind": [1]}', "--token-file", str(tmp_path / "none.txt")], 2, "admin token")
    (tmp_path / "empty.txt").write_text("")
    refused(capsys, ["control", "ws://127.0.0.1:1", '{"wind": [1]}', "--token-file", str(tmp_path / "empty.txt")], 2, "admin token")
    refused(capsys, ["control", "ws://127.0.0.1:1", "{wind", "--token-file", str(token)], 2, "not JSON")
    refused(capsys, ["control", "ws://127.0.0.1:1", "[" * 5000 + "]" * 5000, "--token-file", str(token)], 2, "not JSON")
    refused(capsys, ["control", "ws://127.0.0.1:1", "[1, 2]", "--token-file", str(token)], 2, "JSON object")
    refused(capsys, ["control", "ws://127.0.0.1:1", '{"wind": [1]}', "--token-file", str(token)], 3, "cannot reach")


def test_view_without_a_display_says_so(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    refused(capsys, ["view", "ws://127.0.0.1:1"], 1, "needs a display")


def test_bench_accuracy_checks_its_optional_dependency_first(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)          # as if the bench extra were not installed
    out = tmp_path / "accuracy"
    refused(capsys, ["bench", "accuracy", "--quick", "--out", str(out)], 1, "flatcloud[bench]")
    assert not out.exists()


def test_watch_refuses_an_output_folder(tmp_path, capsys):
    refused(capsys, ["watch", "ws://127.0.0.1:1", "--out", str(tmp_path / "x.txt")], 2, ".npz")
    (tmp_path / "dir.npz").mkdir()
    refused(capsys, ["watch", "ws://127.0.0.1:1", "--out", str(tmp_path / "dir.npz")], 2, "is a directory")


# Scene-file checks belong to server/sim/scene.py; these already hold and stay in the corpus.
def test_scene_files_with_huge_values_are_bad_input(tmp_path, capsys):
    huge = tmp_path / "huge.toml"
    huge.write_text(f"[grid]\nsize = [{'9' * 300}, 4, 4]\n")
    refused(capsys, ["sim", str(huge), "--ticks", "1"], 2, "over the limit")
    refused(capsys, ["serve", str(huge), "--port", "0"], 2, "over the limit")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    folder = tmp_path_factory.mktemp("corpus-daemon")
    tokens = folder / "tokens.toml"
    tokens.write_text(f'viewer = ["{VIEWER}"]\nadmin = ["{ADMIN}"]\n')
    (folder / "scene.toml").write_text(SCENE)
    proc, (port,) = start_daemon(folder, str(folder / "scene.toml"), "--port", "0", "--token-file", str(tokens))
    yield folder, f"ws://127.0.0.1:{port}"
    proc.terminate()
    proc.wait(timeout=30)


def cli(*argv):
    return subprocess.run([sys.executable, "-m", "flatcloud", *argv], capture_output=True, text=True, timeout=120)


def test_wrong_tokens_are_exit_3(daemon, capsys):
    folder, url = daemon
    refused(capsys, ["render", url, "--out", str(folder / "x.png"), "--token", "wrong-token-0000000000"], 3, "UNAUTHORIZED")
    assert not (folder / "x.png").exists()
    refused(capsys, ["watch", url, "--token", "wrong-token-0000000000", "--ticks", "1"], 3, "UNAUTHORIZED")
    viewer_as_admin = folder / "viewer.txt"
    viewer_as_admin.write_text(VIEWER + "\n")
    refused(capsys, ["control", url, '{"wind": [1]}', "--token-file", str(viewer_as_admin)], 3, "admin token")


def test_render_from_a_server_leaves_no_asyncio_noise(daemon):
    folder, url = daemon
    proc = cli("render", url, "--out", str(folder / "live.png"), "--frames", "2", "--token", VIEWER, "--size", "64x48")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "Task was destroyed" not in proc.stderr and "Warning" not in proc.stderr, proc.stderr
    assert (folder / "live_0000.png").exists() and (folder / "live_0001.png").exists()


def test_a_usage_error_in_a_process_is_exit_2_without_traceback():
    proc = cli("serve", "--port", "70000")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "--port" in proc.stderr
