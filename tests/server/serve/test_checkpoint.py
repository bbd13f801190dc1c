"""Checkpoints: atomic, checksummed, and a resumed run equals an uninterrupted one bit for bit."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers import make_scene, random_state
from flatcloud.commands import main
from flatcloud.server.serve.checkpoint import CheckpointError, list_checkpoints, newest_valid, read_checkpoint
from flatcloud.server.serve.checkpoint_writer import write_checkpoint
from flatcloud.server.sim.pipeline import Pipeline


@pytest.mark.parametrize("spread", [1, 3])
@pytest.mark.parametrize("at", [17, 21])
def test_resumed_pipeline_continues_bit_for_bit(tmp_path, spread, at):
    scene = make_scene((33, 12, 7), spread=spread, frames=3)
    whole = Pipeline(scene, random_state(scene.shape, seed=at))
    whole.step(at)
    write_checkpoint(tmp_path, whole)
    whole.step(40 - at)
    ck = newest_valid(tmp_path)
    assert ck.tick == at and ck.scene == scene
    resumed = Pipeline(ck.scene)
    resumed.restore(ck.snapshot)
    resumed.step(40 - at)
    assert resumed.state().equals(whole.state())
    assert np.array_equal(resumed.atlas(), whole.atlas()) and np.array_equal(resumed.density(), whole.density())


def test_cli_checkpoint_then_resume_equals_one_run(tmp_path):
    ck = tmp_path / "ck"
    assert main(["sim", "--ticks", "50", "--checkpoint", str(ck), "--checkpoint-every", "20"]) == 0
    assert [p.name for p in list_checkpoints(ck)] == ["ckpt-000000000050.fcp", "ckpt-000000000040.fcp", "ckpt-000000000020.fcp"]
    assert main(["sim", "--resume", str(ck), "--ticks", "50", "--out", str(tmp_path / "resumed.npz")]) == 0
    assert main(["sim", "--ticks", "100", "--out", str(tmp_path / "whole.npz")]) == 0
    with np.load(tmp_path / "resumed.npz") as a, np.load(tmp_path / "whole.npz") as b:
        assert int(a["tick"]) == int(b["tick"]) == 100
        for key in ("hum", "act", "cld", "atlas", "density"):
            assert np.array_equal(a[key], b[key]), key
    assert not [p for p in ck.iterdir() if p.name.startswith(".") and p.name != ".lock"]   # no temporary files left


@pytest.mark.parametrize("damage", ["truncate", "flip", "magic", "empty"])
def test_damaged_newest_checkpoint_falls_back_to_the_previous(tmp_path, caplog, damage):
    p = Pipeline(make_scene((20, 8, 4)))
    p.step(5)
    write_checkpoint(tmp_path, p)
    p.step(5)
    newest = write_checkpoint(tmp_path, p)
    data = newest.read_bytes()
    newest.write_bytes({"truncate": data[: len(data) // 2], "flip": data[:100] + bytes([data[100] ^ 1]) + data[101:],
                        "magic": b"XXXXXXXX" + data[8:], "empty": b""}[damage])
    with pytest.raises(CheckpointError):
        read_checkpoint(newest)
    with caplog.at_level(logging.WARNING, logger="flatcloud.server"):
        ck = newest_valid(tmp_path)
    assert ck.tick == 5
    assert "skipping checkpoint ckpt-000000000010.fcp" in caplog.text and "previous one" in caplog.text


def test_resume_without_a_valid_checkpoint_is_refused(tmp_path, capsys):
    (tmp_path / "ckpt-000000000007.fcp").write_bytes(b"garbage")
    assert main(["sim", "--resume", str(tmp_path), "--ticks", "3"]) == 2
    assert "none of its 1 checkpoint(s) can be resumed (newest: " in capsys.readouterr().err
    assert main(["sim", "--resume", str(tmp_path / "missing"), "--ticks", "3"]) == 2


def test_resume_refuses_another_scene(tmp_path, capsys):
    assert main(["sim", "--ticks", "5", "--checkpoint", str(tmp_path)]) == 0
    other = tmp_path / "other.toml"
    other.write_text("[grid]\nsize = [8, 8, 8]\n")
    assert main(["sim", str(other), "--resume", str(tmp_path), "--ticks", "3"]) == 2
    assert "another scene" in capsys.readouterr().err


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SCENE = "[grid]\nsize = [32, 24, 12]\n[sim]\nseed = 9\ntick_hz = 40\n[[ellipsoids]]\ncenter = [15, 11, 4]\nradii = [10, 8, 3]\np_ext = 0.001\np_hum = 0.2\np_act = 0.01\n"


def test_kill_9_and_restart_viewers_reconnect_and_hold_the_offline_atlas(tmp_path):
    """Fault test: kill -9 mid-stream, restart on the same checkpoint dir."""
    import asyncio
    import contextlib

    from flatcloud.client.session import StreamViewer
    from flatcloud.server.sim.scene import load_scene

    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(SCENE)
    scene = load_scene(scene_file)
    truth = Pipeline(scene)
    offline = {0: truth.atlas()}
    for t in range(1, 400):
        truth.step()
        offline[t] = truth.atlas()
    port, ck = free_port(), tmp_path / "ck"

    def start():
        pf = tmp_path / f"port-{time.monotonic_ns()}"
        proc = subprocess.Popen([sys.executable, "-m", "flatcloud", "serve", str(scene_file), "--port", str(port), "--port-file", str(pf),
                                 "--checkpoint", str(ck), "--checkpoint-every", "10"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not pf.exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        return proc

    async def follow(viewer, log):
        async with contextlib.aclosing(viewer.updates()) as stream:
            async for u in stream:
                log.append((time.monotonic(), u.tick, u.hash_ok, np.array_equal(viewer.replica.atlas, offline.get(u.tick))))

    async def scenario():
        server = start()
        viewers = [StreamViewer(f"ws://127.0.0.1:{port}", f"v{i}") for i in range(3)]
        logs = [[] for _ in viewers]
        tasks = [asyncio.create_task(follow(v, log)) for v, log in zip(viewers, logs)]
        try:
            while min((log[-1][1] if log else 0) for log in logs) < 35:
                await asyncio.sleep(0.05)
            os.kill(server.pid, signal.SIGKILL)
            server.wait()
            killed_at = max(log[-1][1] for log in logs)
            await asyncio.sleep(0.5)
            server = start()
            restarted = time.monotonic()
            while not all(any(t > restarted for t, *_ in log) for log in logs):
                await asyncio.sleep(0.05)
                assert time.monotonic() - restarted < 10
            await asyncio.sleep(1.0)
            return logs, restarted, killed_at, [v.reconnects for v in viewers]
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            server.terminate()
            server.wait()

    logs, restarted, killed_at, reconnects = asyncio.run(scenario())
    assert all(r >= 1 for r in reconnects)
    for log in logs:
        after = [(t, tick, ok, exact) for t, tick, ok, exact in log if t > restarted]
        first_t, first_tick, ok, exact = after[0]
        assert first_t - restarted < 2.0, f"reconnected {first_t - restarted:.2f} s after the restart"
        assert ok and exact, f"replica at tick {first_tick} differs from the offline run"
        assert killed_at - 10 <= first_tick, "resumed from a checkpoint older than the last one"
        assert all(ok and exact for _, _, ok, exact in after)
