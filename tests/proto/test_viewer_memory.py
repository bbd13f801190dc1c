"""A cell-codec viewer's memory has the bound proto/README.md states ("Viewer memory", proto/memory.py).

Measured, not assumed: each case applies a keyframe in a fresh process (flatcloud/bench/viewer_memory.py) on a
viewer that already holds one, and reports tracemalloc's peak (every buffer NumPy and Python allocate) and the
resident set's growth (Linux's VmHWM after clear_refs).
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from flatcloud.bench import viewer_memory
from flatcloud.proto import memory
from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout

GIB = 1 << 30


def test_the_keyframe_bomb_stays_under_a_gigabyte_and_its_stated_bound():
    """The issue's frame: a few tens of kB of empty planes for 512x512x128, frames 16, spread 16 (it took 2.6 GB)."""
    r = viewer_memory.measure("bomb 512x512x128 box")
    assert r["frame_bytes"] < 64_000
    assert r["rss_peak"] < GIB, r
    assert r["traced_peak"] <= r["frame_bound"], r                  # the bound holds ...
    assert r["traced_peak"] >= 0.75 * r["frame_bound"], r           # ... and predicts the peak within 25 %
    assert 0.75 * r["frame_bound"] <= r["rss_growth"] <= 1.1 * r["frame_bound"], r


def test_a_keyframe_of_random_clouds_stays_within_its_bound():
    r = viewer_memory.measure("random 32x256x256 no spread")
    assert r["traced_peak"] <= r["frame_bound"], r
    assert r["rss_growth"] <= r["frame_bound"], r


def test_the_bound_grows_with_the_grid_and_the_window_as_stated():
    layout = AtlasLayout(512, 512, 128)
    c, w = 512 * 512 * 128, 512 * 512 * 128 // 8
    small = memory.cell_viewer(layout, messages.CellSettings(1, 2, "box", 1), ("smoothing",))
    spread = memory.cell_viewer(layout, messages.CellSettings(1, 16, "box", 16), ("smoothing",))
    off = memory.cell_viewer(layout, messages.CellSettings(1, 16, "box", 16), ())
    assert spread.parts["window planes"] == 31 * w and spread.parts["keyframe planes"] == 62 * w
    assert spread.parts["snapshots"] == 2 * c * 2                  # box r1, 16 x 16: 432 x 16 fits 16 bits
    assert small.parts["snapshots"] == 0 and small.parts["window planes"] == 2 * w
    assert off.parts["window planes"] == w and off.parts["snapshots"] == 0    # no smoothing: the plane alone
    assert off.total() < small.total() < spread.total()
    assert spread.total(1000) == spread.total() + 2000
    # the largest grid and window the scene format allows still has a finite, stated bound
    biggest = memory.cell_viewer(AtlasLayout(512, 512, 512, 16), messages.CellSettings(2, 16, "gaussian", 16), ("smoothing",))
    assert biggest.total() < 8 * GIB and np.isfinite(biggest.total())


def test_an_unknown_case_is_refused_by_name(capsys):
    from flatcloud.commands import main

    assert main(["bench", "viewer-memory", "nope"]) == 2
    assert "unknown case 'nope'" in capsys.readouterr().err


needs_node = pytest.mark.skipif(shutil.which("node") is None or not (viewer_memory.PAGE / "node_modules" / "fzstd").is_dir(),
                                reason="the page's decoder runs under node with its packages (make web)")


@needs_node
def test_the_pages_decoder_holds_the_bomb_within_its_bound():
    """Issue 19, item 1: the page took +2.4 GB for this frame; its decoder now keeps planes packed, streams, slabs."""
    r = viewer_memory.measure("bomb 512x512x128 box", "page")
    assert r["rss_peak"] < GIB, r
    assert 0.6 * r["frame_bound"] <= r["rss_growth"] <= r["frame_bound"], r


@needs_node
def test_the_pages_decoder_holds_a_keyframe_of_random_clouds_within_its_bound():
    r = viewer_memory.measure("random 64x256x256 box r3", "page")
    assert r["rss_growth"] <= r["frame_bound"], r


@needs_node
@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None and shutil.which("chromium-browser") is None, reason="Debian's chromium is not installed")
@pytest.mark.parametrize("where", ["page-worker", "page-main"])
def test_the_page_in_chromium_holds_the_bomb_within_its_bound(where):
    pytest.importorskip("playwright.sync_api")
    r = viewer_memory.measure("bomb 512x512x128 box", where)
    assert r["decoder"] == {"page-worker": "worker", "page-main": "main thread"}[where]
    assert r["rss_peak"] < GIB, r                                    # the page's renderer process, its worker included
    assert r["rss_growth"] <= r["frame_bound"], r
