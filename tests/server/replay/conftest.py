"""Recordings of a live service, made once per session, for the replay tests (and the truth they are held to)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from flatcloud.proto import messages
from helpers import offline_atlases, record_live, small_scene

TICKS = 90


@pytest.fixture(scope="session")
def scene():
    return replace(small_scene(tick_hz=50.0), source="<replay test>")


@pytest.fixture(scope="session")
def truth(scene):
    """The exact atlas of every tick (the simulation run in this process)."""
    return offline_atlases(scene, TICKS + 20)


@pytest.fixture(scope="session")
def cell_recording(tmp_path_factory, scene):
    path = tmp_path_factory.mktemp("rec") / "cells.mcap"
    stats = record_live(path, scene, TICKS, keyframe_every=20)
    assert stats.codec == "cells" and stats.hash_mismatches == 0
    return path


@pytest.fixture(scope="session")
def atlas_recording(tmp_path_factory, scene):
    path = tmp_path_factory.mktemp("rec") / "atlas.mcap"
    stats = record_live(path, scene, TICKS, keyframe_every=20, codecs=(messages.Codec.ATLAS,))
    assert stats.codec == "atlas"
    return path
