"""``flatcloud serve`` / ``watch`` / ``demo`` as an operator runs them: real processes over localhost."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import numpy as np

from flatcloud.commands import main
from helpers import start_daemon

SCENE = """
[grid]
size = [32, 24, 12]
[sim]
seed = 5
tick_hz = 50
[[ellipsoids]]
center = [15, 11, 4]
radii = [10, 8, 3]
p_ext = 0.001
p_hum = 0.2
p_act = 0.01
"""


def start_server(tmp_path, *args):
    proc, (port,) = start_daemon(tmp_path, "--port", "0", *args, log=open(tmp_path / "server.log", "w"))
    return proc, f"ws://127.0.0.1:{port}"


def test_streamed_run_equals_offline_sim(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    server, url = start_server(tmp_path, str(scene), "--ticks", "40")
    try:
        assert main(["watch", url, "--until", "40", "--out", str(tmp_path / "watched.npz")]) == 0
        assert server.wait(timeout=60) == 0
    finally:
        server.kill()
    out = capsys.readouterr().out
    assert "hash ok" in out and "MISMATCH" not in out and "replica at tick 40 valid" in out
    assert main(["sim", str(scene), "--ticks", "40", "--out", str(tmp_path / "sim.npz")]) == 0
    with np.load(tmp_path / "watched.npz") as w, np.load(tmp_path / "sim.npz") as s:
        assert int(w["tick"]) == int(s["tick"]) == 40
        assert np.array_equal(w["atlas"], s["atlas"])
        assert int(w["seed"]) == 5 and w["density"].shape == (12, 24, 32)
    log = (tmp_path / "server.log").read_text()
    assert "viewer 'watch' connected" in log and "closed" in log


def test_sigterm_shuts_down_gracefully(tmp_path):
    server, url = start_server(tmp_path)
    watcher = subprocess.Popen([sys.executable, "-m", "flatcloud", "watch", url, "--no-reconnect", "--quiet"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    server.send_signal(signal.SIGTERM)
    assert server.wait(timeout=30) == 0
    out, err = watcher.communicate(timeout=30)
    log = (tmp_path / "server.log").read_text()
    assert "signal received: shutting down" in log and "stopped at tick" in log
    assert watcher.returncode == 0 and "replica at tick" in out and "valid" in out
    assert "SHUTTING_DOWN" in err


def test_watch_reports_an_unreachable_server(capsys):
    assert main(["watch", "ws://127.0.0.1:9", "--no-reconnect"]) == 3
    assert "cannot reach ws://127.0.0.1:9" in capsys.readouterr().err


def test_serve_refuses_a_bad_scene_before_listening(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nsize = [0, 1, 1]\n")
    assert main(["serve", str(bad), "--port", "0"]) == 2
    assert "[grid].size" in capsys.readouterr().err


def test_demo_shows_two_viewers_in_sync(tmp_path, capsys):
    # 60 ticks (3 s at 20 Hz): the viewers must join before the server's last tick, and five
    # processes starting at once on a loaded 2-core machine took over the 1.5 s that 30 ticks left.
    assert main(["demo", "--ticks", "60", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "byte-identical" in out and out.count("replica at tick 60 valid") == 2
    assert re.search(r"bytes per viewer per tick: cell codec \d+ B, atlas codec \d+ B", out)
    assert (tmp_path / "atlas.png").exists()


def test_watch_with_either_codec_equals_offline_sim_and_reports_bytes_per_tick(tmp_path, capsys):
    """One server waiting for its two viewers (--wait-viewers), one watching with the cell codec and one with the atlas
    codec: both replicas equal the offline run, and each summary names its codec and its bytes per tick."""
    import threading

    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    server, url = start_server(tmp_path, str(scene), "--ticks", "30", "--wait-viewers", "2", "--wait-timeout", "60")
    codes = {}
    try:
        def watch(codec):
            codes[codec] = main(["watch", url, "--until", "30", "--codec", codec, "--quiet", "--name", codec,
                                 "--out", str(tmp_path / f"{codec}.npz")])
        threads = [threading.Thread(target=watch, args=(c,)) for c in ("cells", "atlas")]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert server.wait(timeout=60) == 0
    finally:
        server.kill()
    assert codes == {"cells": 0, "atlas": 0}
    out = capsys.readouterr().out
    per_tick = {c: int(re.search(rf"with the {c} codec: .*? (\d+) B per tick", out).group(1)) for c in ("cells", "atlas")}
    assert 0 < per_tick["cells"] < per_tick["atlas"]
    assert main(["sim", str(scene), "--ticks", "30", "--out", str(tmp_path / "sim.npz")]) == 0
    with np.load(tmp_path / "sim.npz") as s, np.load(tmp_path / "cells.npz") as c, np.load(tmp_path / "atlas.npz") as a:
        assert np.array_equal(c["atlas"], s["atlas"]) and np.array_equal(a["atlas"], s["atlas"])
    log = (tmp_path / "server.log").read_text()
    assert "waiting for 2 viewers before the first tick" in log and "2 viewers streaming: ticking" in log
