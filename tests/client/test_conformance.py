"""``flatcloud conformance``: our Python viewer and the page's (under node) pass the vectors and a live stream; a viewer
with one smoothing tap broken, one that refuses nothing, and one that dies are all failed, with the reason."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from helpers import ROOT



def conformance(*viewer: str, live: int = 20) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "flatcloud", "conformance", "--live-ticks", str(live)]
    if viewer:
        args += ["--", *viewer]
    return subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)


def test_our_python_viewer_passes_the_vectors_and_a_live_stream():
    done = conformance()
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 mismatches" in done.stdout and "live stream: 21 frames" in done.stdout


@pytest.mark.skipif(shutil.which("node") is None or not (ROOT / "client/web/node_modules").exists(),
                    reason="node and the page's node_modules (make web) are needed")
def test_the_pages_viewer_passes_under_node():
    done = conformance("node", str(ROOT / "client/web/test/conformance_viewer.mjs"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "passes" in done.stdout


BROKEN_TAP = """
import flatcloud.proto.smoothing as s
spatial = s.Smoothing.spatial_weights
def broken(self):
    w = spatial(self).copy()
    w[0] += 1                                   # one tap of the spatial window off by one
    return w
s.Smoothing.spatial_weights = broken
import runpy
runpy.run_module("flatcloud.client.conformance", run_name="__main__")
"""

ACCEPTS_ALL = """
import sys, struct
while (head := sys.stdin.buffer.read(4)):
    sys.stdin.buffer.read(struct.unpack(">I", head)[0])
    print("welcome", flush=True)
"""


def test_a_viewer_with_one_smoothing_tap_broken_fails():
    done = conformance(sys.executable, "-c", BROKEN_TAP, live=5)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "fails" in done.stdout and "want '" in done.stdout
    assert "flatcloud: error: the viewer gave" in done.stderr


def test_a_viewer_that_refuses_nothing_fails_on_every_refused_vector():
    done = conformance(sys.executable, "-c", ACCEPTS_ALL, live=0)
    assert done.returncode == 1
    assert "refused split_death_rank_past_the_set_cells" in done.stdout and "want 'refused'" in done.stdout


def test_a_viewer_that_dies_is_a_clear_failure():
    done = conformance(sys.executable, "-c", "import sys; sys.exit(3)", live=0)
    assert done.returncode == 1 and "the viewer exited" in done.stderr
