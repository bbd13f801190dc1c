"""Waiting for a ``flatcloud serve --port-file FILE`` started in another process.

The daemon writes its port file atomically once it listens (the WebSocket
port, then the operations port if any, one per line), so the file's
existence means the server is ready.  Used by ``flatcloud demo``, ``flatcloud
bench soak`` and the tests.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

POLL_S = 0.05


class ServerDidNotStart(RuntimeError):
    """The server process exited, or wrote no port file in time."""


def wait_for_port_file(path: str | Path, proc: subprocess.Popen, timeout: float) -> list[int]:
    """Wait until ``proc`` writes its port file ``path``; return its ports.

    Raises :class:`ServerDidNotStart` if ``proc`` exits first or ``timeout`` seconds pass; the caller
    stops ``proc`` (it may still be running).
    """
    path = Path(path)
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            code = proc.poll()
            raise ServerDidNotStart("the server exited with code %d" % code if code is not None
                                    else f"the server wrote no port file within {timeout:g} s")
        time.sleep(POLL_S)
    return [int(p) for p in path.read_text().split()]


def stop_process(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGTERM ``proc`` (a daemon started for a benchmark or a run) and wait; SIGKILL it if it outlasts ``timeout``."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
