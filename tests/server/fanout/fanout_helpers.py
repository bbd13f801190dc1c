"""What the relay tests share: an origin publishing to NATS, an in-process relay, a viewer that keeps every frame.

The ``nats_server`` fixture lives in this folder's ``conftest.py``; tests import these with
``from fanout_helpers import ...``.
"""

from __future__ import annotations

import contextlib

from flatcloud.client.session import StreamViewer
from flatcloud.proto import messages
from flatcloud.server.fanout.publisher import FramePublisher
from flatcloud.server.fanout.nats_stream import NatsOptions
from flatcloud.server.fanout.relay import RelayService
from flatcloud.server.serve.service import WeatherService

WEATHER = "test"
KEYFRAME_EVERY = 5
CELLS, ATLAS, BOTH = (messages.Codec.CELLS,), (messages.Codec.ATLAS,), (messages.Codec.CELLS, messages.Codec.ATLAS)


async def start_origin(scene, nats_url, *, weather=WEATHER, keyframe_every=KEYFRAME_EVERY, max_ticks=None, signer=None,
                       checkpoint_dir=None, epoch_shift_us=0):
    """A started WeatherService and the FramePublisher it feeds: (service, publisher)."""
    svc = WeatherService(scene, port=0, max_ticks=max_ticks, checkpoint_dir=checkpoint_dir)
    svc.epoch += epoch_shift_us                          # what a clock that stepped back gives a restart
    await svc.start()
    pub = FramePublisher(svc, NatsOptions((nats_url,)), weather, keyframe_every=keyframe_every, signer=signer)
    await pub.start()
    svc.frame_sinks.append(pub)
    return svc, pub


async def stop_origin(svc, pub):
    await svc.stop()
    await pub.stop()


def relay(nats_url, weather=WEATHER, **options) -> RelayService:
    """An in-process relay of ``weather`` on a free port (use it as ``async with``)."""
    return RelayService(NatsOptions((nats_url,)), weather, port=0, **options)


async def follow(url, name, until, sink, codecs=BOTH):
    """A viewer that appends (update, a copy of its atlas) to ``sink`` until tick ``until``; returns the viewer."""
    viewer = StreamViewer(url, name, reconnect=False, codecs=codecs)
    async with contextlib.aclosing(viewer.updates()) as stream:
        async for u in stream:
            sink.append((u, viewer.replica.atlas.copy()))
            if u.tick >= until:
                break
    return viewer
