"""Make the built-in recording (flatcloud/testing/data/default.mcap): the built-in scene, recorded from a live service.

``python -m flatcloud.testing.make_recording [--ticks N]``.  tests/flatcloud/test_plugin.py checks that replaying it
gives the offline run's atlases, so a change to the simulation that would make it stale fails there first.
"""

from __future__ import annotations

import argparse
import asyncio

from flatcloud.testing.daemon import builtin_recording

TICKS, KEYFRAME_EVERY = 200, 50


async def make(ticks: int) -> None:
    from flatcloud.recording.recorder import record
    from flatcloud.server.serve.service import WeatherService
    from flatcloud.server.sim.scene import default_scene

    path = builtin_recording()
    tmp = path.with_suffix(".tmp.mcap")
    async with WeatherService(default_scene(), port=0, wait_viewers=1) as svc:     # from tick 0: the recorder is its first viewer
        stats = await record(svc.url, tmp, ticks=ticks, keyframe_every=KEYFRAME_EVERY)
    tmp.replace(path)
    print(f"{path}: ticks {stats.first}..{stats.last}, {stats.file_bytes} B, {stats.seek_points} seek points")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--ticks", type=int, default=TICKS)
    asyncio.run(make(p.parse_args().ticks))


if __name__ == "__main__":
    main()
