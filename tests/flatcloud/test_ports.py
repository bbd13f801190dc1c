"""flatcloud.core.ports: waiting for a server's port file."""

from __future__ import annotations

import subprocess
import sys

import pytest

from flatcloud.core.ports import ServerDidNotStart, wait_for_port_file


def test_wait_for_port_file_returns_the_ports(tmp_path):
    path = tmp_path / "ports"
    proc = subprocess.Popen([sys.executable, "-c", f"import pathlib, time; pathlib.Path({str(path)!r}).write_text('8765\\n9100\\n'); time.sleep(30)"])
    try:
        assert wait_for_port_file(path, proc, 60) == [8765, 9100]
    finally:
        proc.kill()
        proc.wait()


def test_a_server_that_exits_first_did_not_start(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(4)"])
    with pytest.raises(ServerDidNotStart, match="exited with code 4"):
        wait_for_port_file(tmp_path / "ports", proc, 60)


def test_a_server_that_writes_no_port_file_in_time_did_not_start(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with pytest.raises(ServerDidNotStart, match="no port file within 0.2 s"):
            wait_for_port_file(tmp_path / "ports", proc, 0.2)
    finally:
        proc.kill()
        proc.wait()
