"""A game server's integration test against flatcloud, with the ``flatcloud_*`` fixtures of flatcloud's pytest plugin.

The game keeps a weather replica for its gameplay (here: "is this airfield under cloud?") from a flatcloud stream.
In CI it runs against a replay of a recording, so the job needs no OpenCL and no kernel compile, and the weather is
the same on every run.  Run with ``pytest docs/examples/test_game_server.py`` once flatcloud is installed.
"""

from __future__ import annotations

import numpy as np


class GameWeather:
    """The game's side: a cloud-cover query over the replica a flatcloud viewer keeps."""

    def __init__(self, watched) -> None:
        layout = watched.replica.layout
        self.density = layout.unpack(watched.replica.atlas).astype(np.float32) / layout.max_value   # (z, y, x)

    def cloud_cover(self, x0: int, y0: int, x1: int, y1: int) -> float:
        column = self.density[:, y0:y1, x0:x1].max(axis=0)
        return float((column > 0.1).mean())


def test_the_game_reads_the_same_weather_as_the_server(flatcloud_daemon, flatcloud_watch, flatcloud_assert_replica):
    seen = flatcloud_watch(flatcloud_daemon.url, ticks=30, token=flatcloud_daemon.tokens.viewer)
    flatcloud_assert_replica(flatcloud_daemon, seen)                 # texel for texel what the server served
    weather = GameWeather(seen)
    assert 0.0 <= weather.cloud_cover(0, 0, 64, 64) <= 1.0
    assert weather.cloud_cover(24, 24, 40, 40) >= weather.cloud_cover(0, 0, 8, 8)   # the built-in scene's source is central


def test_both_codecs_give_the_game_one_weather(flatcloud_replay, flatcloud_watch):
    daemon = flatcloud_replay(from_tick=100)
    cells = flatcloud_watch(daemon.url, until=150, codec="cells", token=daemon.tokens.viewer)
    atlas = flatcloud_watch(daemon.url, until=cells.tick, codec="atlas", token=daemon.tokens.viewer)
    assert cells.tick == atlas.tick and np.array_equal(cells.replica.atlas, atlas.replica.atlas)


def test_a_wrong_token_is_refused(flatcloud_daemon, flatcloud_watch):
    import pytest

    from flatcloud.core.errors import Refused

    with pytest.raises(Refused, match="UNAUTHORIZED"):
        flatcloud_watch(flatcloud_daemon.url, ticks=1, token="not-the-token")
