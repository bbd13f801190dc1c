"""The relay's pure core without NATS: which frame a viewer at a baseline is sent, gaps, epochs, meta, reads.

Messages are fed as NATS would deliver them (subject, headers, bytes) to a :class:`RelayCore`, and what it asks its
shell to do (:class:`Effects`) is checked; a few tests feed a RelayService that was never started, for what the
shell does with those effects (closing viewers, refusing them before the stream is complete).
"""

from __future__ import annotations

import asyncio

import pytest

from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.session import ServerSession
from flatcloud.server.serve.connection import Viewer
from flatcloud.server.fanout.nats_stream import (
    H_BASE, H_EPOCH, H_TICK, H_WEATHER, NatsOptions, check_weather, stream_name, subject,
)
from flatcloud.server.fanout.relay import RelayService
from flatcloud.server.fanout.relay_core import RelayCore

W = "test"


class Core(RelayCore):
    """The core as these tests drive it: every read of the stream it asks its shell for is kept in ``reads``."""

    def __init__(self, ring_ticks=256) -> None:
        super().__init__(W, ring_ticks)
        self.reads: list[bool] = []

    def take(self, *args, **kwargs):
        effects = super().take(*args, **kwargs)
        if effects.read is not None:
            self.reads.append(effects.read)
        return effects


def summary(seed=1):
    return messages.SceneSummary(AtlasLayout(8, 8, 4), 10.0, (), messages.Light(), seed, "<ring>")


def relay(ring_ticks=256):
    return Core(ring_ticks)


def shell():
    """A relay service never started (no NATS): fed through its shell, whose effects need no read."""
    return RelayService(NatsOptions(("nats://127.0.0.1:1",)), W)


def feed(r, subj, headers, data, live=True):
    """One message into a core (its Effects back) or a service's shell."""
    return r.deliver(subj, headers, data, live) if isinstance(r, RelayService) else r.take(subj, headers, data, live)


def meta(r, epoch, tick=0, seed=1):
    return feed(r, subject(W, "meta"), {H_EPOCH: str(epoch), H_TICK: str(tick)}, messages.encode(messages.SceneUpdate(tick, summary(seed))))


def current(r, codec, weather):
    """The ``Flatcloud-Weather`` header the origin would give a frame: the newest meta's first tick unless told."""
    if weather is None:
        scenes = r.rings[codec].scenes
        weather = scenes[-1].tick if scenes else 0
    return str(weather)


def key(r, epoch, tick, weather=None):
    return feed(r, subject(W, "atlas", "key"), {H_EPOCH: str(epoch), H_TICK: str(tick), H_WEATHER: current(r, messages.Codec.ATLAS, weather)},
            frame(b"K%d" % tick, tick))


def delta(r, epoch, tick, base=None, weather=None):
    base = tick - 1 if base is None else base
    return feed(r, subject(W, "atlas", "delta", tick), {H_EPOCH: str(epoch), H_TICK: str(tick), H_BASE: str(base),
                                                 H_WEATHER: current(r, messages.Codec.ATLAS, weather)}, frame(b"D%d" % tick, tick, base))


HASH = bytes(16)


def frame(label: bytes, tick: int, base: int | None = None, cells: bool = False) -> bytes:
    """A real frame of the kind a relay forwards, its payload the test's label (K10, D11, CK3, ...)."""
    if cells:
        msg = messages.CellKeyframe(tick, label, HASH, 0) if base is None else messages.CellDelta(base, tick, (label,) * (tick - base), HASH, 0)
    else:
        msg = messages.Keyframe(tick, label, HASH, 0) if base is None else messages.Delta(base, tick, (), label, HASH, 0)
    return messages.encode(msg)


def label(data: bytes) -> str:
    msg = messages.decode(data)
    return {messages.Keyframe: lambda: msg.atlas, messages.Delta: lambda: msg.diffs, messages.CellKeyframe: lambda: msg.payload,
            messages.CellDelta: lambda: msg.steps[0]}[type(msg)]().decode()


def path(r, baseline):
    """The frames a viewer at ``baseline`` is sent, in order, until it is at the newest tick."""
    out = []
    for _ in range(1000):
        f = r.next_frame(baseline)
        if f is None:
            return out
        out.append(label(f.data))
        baseline = f.tick
    raise AssertionError("no end")


def test_joiner_gets_the_keyframe_then_the_deltas_after_it():
    r = relay()
    meta(r, 5)
    key(r, 5, 10)
    for t in range(11, 14):
        delta(r, 5, t)
    assert path(r, None) == ["K10", "D11", "D12", "D13"]
    assert path(r, 12) == ["D13"]
    assert path(r, 13) == []


def test_fewer_frames_wins_and_a_viewer_never_goes_back():
    r = relay()
    meta(r, 5)
    key(r, 5, 0)
    for t in range(1, 21):
        delta(r, 5, t)
        if t == 18:
            key(r, 5, 18)
    assert path(r, 2) == ["K18", "D19", "D20"]          # 18 deltas against a keyframe and 2
    assert path(r, 17) == ["D18", "D19", "D20"]
    assert path(r, 25) == []                             # ahead (a stale baseline): nothing, never an older keyframe


def test_a_gap_empties_the_ring_until_the_next_keyframe():
    r = relay()
    meta(r, 5)
    key(r, 5, 0)
    delta(r, 5, 1)
    delta(r, 5, 3)                                      # 2 was lost
    assert r.newest is None and path(r, 1) == [] and path(r, None) == []
    delta(r, 5, 4)                                      # still nothing to chain onto
    assert path(r, None) == []
    key(r, 5, 4)
    delta(r, 5, 5)
    assert path(r, 1) == ["K4", "D5"] and path(r, None) == ["K4", "D5"]
    assert r.stats.gaps == 1


def test_a_delta_whose_base_is_not_the_tick_before_is_never_chained():
    r = relay()
    meta(r, 5)
    key(r, 5, 0)
    delta(r, 5, 2, base=0)                              # from a baseline other than the newest
    assert path(r, 0) == [] and r.newest is None


def test_old_epochs_are_dropped_and_a_new_one_closes_viewers():
    core = relay()
    meta(core, 5)
    key(core, 5, 0)
    assert key(core, 4, 7).restarted is None and core.stats.stale == 1   # an older origin's keyframe, still retained
    effects = meta(core, 6)
    assert effects.restarted == 6 and effects.wake and core.epoch == 6 and core.newest is None
    r = shell()                                         # what the shell does with it: every viewer is closed
    meta(r, 5)
    key(r, 5, 0)
    delta(r, 5, 1)
    session = ServerSession()
    session.receive(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "", "v")))
    session.accept(messages.Welcome(summary(), 5))
    session.data_to_send()
    v = Viewer("v", "?", session, baseline=1)
    r.viewers.add(v)
    meta(r, 6)
    assert r.epoch == 6 and r.newest is None and session.closed
    sent = [messages.decode(d) for d in session.data_to_send()]
    assert isinstance(sent[-1], messages.Error) and sent[-1].code is messages.ErrorCode.SHUTTING_DOWN and "restarted" in sent[-1].message
    key(r, 6, 0)
    assert path(r.core, None) == ["K0"]


def test_a_changed_scene_is_forwarded_as_published_and_a_repeated_meta_is_not():
    r = relay()
    meta(r, 5)
    key(r, 5, 0)
    meta(r, 5, 0)                                       # republished with a keyframe: the same first tick
    ring = r.rings[messages.Codec.ATLAS]
    assert ring.updates(0, 10, 0) == ([], False)
    meta(r, 5, 11, seed=2)
    updates, forgotten = ring.updates(0, 11, 0)
    assert not forgotten and [messages.decode(e.data) for e in updates] == [messages.SceneUpdate(11, summary(2))] and r.scene == summary(2)
    assert ring.updates(11, 12, 11) == ([], False)      # told already


def test_a_frame_whose_meta_was_lost_is_held_until_the_meta_comes_and_never_paired_with_the_weather_before():
    """The origin's publish of the meta at a weather change failed: the frames of that tick name the new weather's
    first tick, so no viewer (following or joining) is sent them until the meta republished with the next keyframe."""
    r = relay()
    asked = r.reads
    meta(r, 5)
    key(r, 5, 0)
    delta(r, 5, 1)
    delta(r, 5, 2, weather=2)                           # the change at 2; its meta was lost
    key(r, 5, 2, weather=2)
    assert path(r, 1) == [] and path(r, None) == []     # neither D2 nor K2 goes out with the weather of tick 0
    assert asked == [True]                              # the retained meta is read once for that weather
    delta(r, 5, 3, weather=2)
    assert asked == [True] and path(r, 1) == []
    meta(r, 5, 2, seed=2)                               # republished with the next keyframe: SceneUpdate(2, ...)
    assert path(r, 1) == ["D2", "D3"] and path(r, None) == ["K2", "D3"]
    updates, _ = r.rings[messages.Codec.ATLAS].updates(0, 2, 1)
    assert [messages.decode(e.data) for e in updates] == [messages.SceneUpdate(2, summary(2))]


def test_a_frame_whose_weather_never_comes_is_never_served_and_the_next_paired_keyframe_goes_past_it():
    r = relay()
    meta(r, 5)
    key(r, 5, 0)
    delta(r, 5, 1)
    delta(r, 5, 2, weather=2)                           # a change at 2 whose meta is lost for good ...
    meta(r, 5, 3, seed=3)                               # ... and another at 3
    delta(r, 5, 3)
    assert path(r, 1) == [] and path(r, None) == ["K0", "D1"]
    key(r, 5, 4)
    assert path(r, 1) == ["K4"] and path(r, 3) == ["K4"] and path(r, None) == ["K4"]


def test_a_weather_change_with_an_unchanged_summary_still_pairs_its_frames():
    r = relay()
    meta(r, 5)
    key(r, 5, 0)
    meta(r, 5, 1)                                       # the same summary, a new first tick (e.g. a change undone)
    delta(r, 5, 1)
    assert path(r, 0) == ["D1"] and r.rings[messages.Codec.ATLAS].scene_in_force(1).tick == 1


def test_a_viewer_welcomed_while_one_flavours_meta_is_late_is_told_its_own_weather():
    """The cells meta of a change came, the atlas one not yet: the Welcome's first tick is the older one, so the atlas
    viewer is still told the atlas meta of the change before the frame of its tick."""
    r = relay()
    meta(r, 5)
    cell_meta(r, 5, 0)
    key(r, 5, 0)
    cell_meta(r, 5, 2, wind=(2.0,))
    delta(r, 5, 1)
    delta(r, 5, 2, weather=2)
    tick, scenes = r.scene_at(2)
    assert tick == 0 and scenes.atlas.tick == 0 and scenes.cells.tick == 2
    meta(r, 5, 2, seed=2)
    updates, _ = r.rings[messages.Codec.ATLAS].updates(tick, 2, 1)
    assert [e.tick for e in updates] == [2] and path(r, 1) == ["D2"]


def cell_summary(seed=1, wind=(1.0,)):
    return messages.SceneSummary(AtlasLayout(8, 8, 4), 10.0, ("wind",), messages.Light(), seed, "<ring>",
                          messages.CellSettings(1, 1, "box", 1, tuple(wind)))


def cell_meta(r, epoch, tick, wind=(1.0,)):
    return feed(r, subject(W, "cells", "meta"), {H_EPOCH: str(epoch), H_TICK: str(tick)}, messages.encode(messages.SceneUpdate(tick, cell_summary(wind=wind))))


def cell_frame(r, epoch, tick, keyframe=False, weather=None):
    headers = {H_EPOCH: str(epoch), H_TICK: str(tick), H_WEATHER: current(r, messages.Codec.CELLS, weather)}
    if not keyframe:
        headers[H_BASE] = str(tick - 1)
    return feed(r, subject(W, "cells", *(("key",) if keyframe else ("delta", tick))), headers,
            frame(b"%s%d" % (b"CK" if keyframe else b"CD", tick), tick, None if keyframe else tick - 1, cells=True))


def cell_path(r, baseline, told):
    """What a cell viewer at ``baseline``, told the weather of tick ``told``, is sent (CodecRing.next_send, as the
    relay's sender asks it): scene update ticks and frames, in order."""
    ring, out = r.rings[messages.Codec.CELLS], []
    for _ in range(1000):
        step = ring.next_send(baseline, told)
        if step is None:
            return out
        if step.frame is None:                          # re-keyed: a weather it may have missed
            baseline = None
            continue
        for e in step.scenes:
            out.append(f"U{e.tick}")
            told = e.tick
        out.append(label(step.frame.data))
        baseline = step.frame.tick
    raise AssertionError("no end")


def test_cells_have_their_own_ring_and_timeline_and_are_offered_once_published():
    r = relay()
    meta(r, 5)
    assert r.codecs == (messages.Codec.ATLAS,)                 # the origin publishes no cell codec (yet)
    cell_meta(r, 5, 0)
    assert r.codecs == (messages.Codec.CELLS, messages.Codec.ATLAS)
    key(r, 5, 0)
    cell_frame(r, 5, 0, keyframe=True)
    for t in range(1, 4):
        delta(r, 5, t)
        cell_frame(r, 5, t)
    assert path(r, None) == ["K0", "D1", "D2", "D3"] and cell_path(r, None, 0) == ["CK0", "CD1", "CD2", "CD3"]
    tick, scenes = r.scene_at(r.newest_for(messages.Codec.CELLS))
    assert tick == 0 and r.summary(scenes, cells=True) == cell_summary() and r.summary(scenes) == summary()


def test_a_cell_viewer_is_told_each_weather_before_the_frame_of_its_tick():
    r = relay()
    meta(r, 5)
    cell_meta(r, 5, 0)
    cell_frame(r, 5, 0, keyframe=True)
    for t in range(1, 7):
        if t in (3, 5):
            cell_meta(r, 5, t, wind=(float(t),))        # a weather change: its meta comes before its tick's frames
        cell_frame(r, 5, t)
    assert cell_path(r, None, 0) == ["CK0", "CD1", "CD2", "U3", "CD3", "CD4", "U5", "CD5", "CD6"]
    assert cell_path(r, 3, 3) == ["CD4", "U5", "CD5", "CD6"]


def test_a_cell_frame_whose_meta_was_lost_waits_for_it_and_then_gets_it_first():
    r = relay()
    meta(r, 5)
    cell_meta(r, 5, 0)
    cell_frame(r, 5, 0, keyframe=True)
    cell_frame(r, 5, 1)
    cell_frame(r, 5, 2, weather=2)                      # the wind changed at 2; the cells meta was lost
    assert cell_path(r, 1, 0) == []                     # never CD2 with the wind of tick 0
    cell_meta(r, 5, 2, wind=(2.0,))
    assert cell_path(r, 1, 0) == ["U2", "CD2"]


def test_a_cell_keyframe_whose_weather_is_not_known_is_not_served():
    """After a NATS outage the relay does not know what changed meanwhile: cell keyframes before the first meta read
    afterwards are not served, and a cell viewer whose baseline is older than that meta gets the next keyframe."""
    r = relay()
    meta(r, 5)
    cell_meta(r, 5, 0)
    cell_frame(r, 5, 0, keyframe=True)
    cell_frame(r, 5, 1)
    r.rings[messages.Codec.CELLS].missed = True                      # NATS went away ...
    cell_frame(r, 5, 2)
    cell_meta(r, 5, 4, wind=(2.0,))                     # ... the first meta after it
    assert r.rings[messages.Codec.CELLS].known_from == 4
    assert cell_path(r, 1, 0) == [] and cell_path(r, None, 0) == []   # CK0's weather at 2..4 unknown: wait
    cell_frame(r, 5, 4, keyframe=True)
    assert cell_path(r, 1, 0) == ["U4", "CK4"] and cell_path(r, None, 0) == ["U4", "CK4"]
    cell_frame(r, 5, 5)
    assert cell_path(r, 4, 4) == ["CD5"]
    # the atlas ring kept its timeline (no outage there): its keyframe of a known weather is served
    key(r, 5, 0)
    assert path(r, None) == ["K0"]


def test_a_cell_keyframe_older_than_the_weather_a_viewer_was_told_is_not_served():
    r = relay()
    meta(r, 5)
    cell_meta(r, 5, 0)
    cell_frame(r, 5, 0, keyframe=True)
    assert cell_path(r, None, 3) == []                  # welcomed with the weather of tick 3: CK0 would be read with it
    assert cell_path(r, None, 0) == ["CK0"]


def test_the_ring_is_bounded_and_an_unjoinable_key_is_forgotten():
    r = relay(ring_ticks=4)
    meta(r, 5)
    key(r, 5, 0)
    for t in range(1, 10):
        delta(r, 5, t)
    assert list(r.deltas) == [6, 7, 8, 9] and r.key is None
    assert path(r, None) == [] and path(r, 6) == ["D7", "D8", "D9"]


def test_frames_without_headers_are_ignored():
    r = relay()
    r.take(subject(W, "atlas", "key"), {}, b"x")
    assert r.newest is None and r.stats.dropped == {"headers": 1}


@pytest.mark.parametrize("name", ["", "a.b", "a b", "x" * 65, "*", ">"])
def test_weather_names_that_are_not_one_subject_token_are_refused(name):
    from flatcloud.core.errors import BadInput

    with pytest.raises(BadInput, match="weather name"):
        check_weather(name)


def test_names():
    assert stream_name("my-sky") == "FLATCLOUD_MY_SKY" and subject("a", "atlas", "delta", 3) == "flatcloud.a.atlas.delta.3"


def test_nats_options_are_checked():
    from flatcloud.core.errors import BadInput

    with pytest.raises(BadInput, match="nats://"):
        NatsOptions(("http://x",)).check()
    with pytest.raises(BadInput, match="go together"):
        NatsOptions(("nats://127.0.0.1:4222",), user="u").check()
    with pytest.raises(BadInput, match="no such file"):
        NatsOptions(("nats://127.0.0.1:4222",), creds="/nonexistent.creds").check()


def test_asyncio_unused():      # the table is plain code: no event loop was needed above
    with pytest.raises(RuntimeError):
        asyncio.get_running_loop()


def test_a_gap_reads_the_retained_values_once_until_a_keyframe_comes_live():
    r = relay()
    reads = r.reads
    meta(r, 5)
    cell_meta(r, 5, 0)
    key(r, 5, 0)
    cell_frame(r, 5, 0, keyframe=True)
    delta(r, 5, 1)
    cell_frame(r, 5, 1)
    assert reads == []
    delta(r, 5, 3)                                      # 2 was lost: read JetStream now, once more after a read under way
    cell_frame(r, 5, 3)
    assert reads == [True, True] and r.rings[messages.Codec.ATLAS].missed and r.rings[messages.Codec.CELLS].missed
    delta(r, 5, 5)                                      # another hole before the next keyframe: no second read
    assert reads == [True, True]
    key(r, 5, 6)                                        # the origin's keyframe, live: a later gap reads again
    delta(r, 5, 7)
    delta(r, 5, 9)
    assert reads == [True, True, True]
    # what a read brings back is taken like any frame, but it does not re-arm the gap read (it is not live)
    r.take(subject(W, "atlas", "key"), {H_EPOCH: "5", H_TICK: "9", H_WEATHER: "0"}, frame(b"K9", 9), live=False)
    delta(r, 5, 11)
    assert reads == [True, True, True] and path(r, 9) == []


def test_a_slow_consumer_counts_as_a_gap_in_every_codec():
    r = relay()
    effects = r.slow_consumer()
    assert effects.read is True and all(ring.missed for ring in r.rings.values()) and r.stats.slow_consumer == 1


# -- who is welcomed before the stream is complete -----------------------------------------------

def first_answer(r, codecs):
    """Connect one viewer accepting ``codecs`` to the relay's handler (no NATS): how its first connection ended."""
    from websockets import ConnectionClosed
    from websockets.asyncio.server import serve

    from flatcloud.client.session import ServerRefused, StreamViewer

    async def main():
        async with serve(r.handler, "127.0.0.1", 0) as server:
            viewer = StreamViewer(f"ws://127.0.0.1:{server.sockets[0].getsockname()[1]}", "v", reconnect=False, codecs=codecs)
            try:
                async for _ in viewer.updates():
                    return "welcomed"
            except ServerRefused as exc:
                return exc.code.name
            except ConnectionClosed as exc:
                return "try again" if exc.rcvd is not None and exc.rcvd.code == 1013 else f"closed {exc.rcvd}"
            return "ended"

    return asyncio.run(main())


def test_a_cell_viewer_arriving_between_the_two_metas_is_told_to_try_again_not_refused_for_good():
    """The origin publishes ``meta`` then ``cells.meta`` then the keyframes: in between, the relay offers the atlas
    codec only, and a viewer accepting only the cell codec was refused as having no common codec (CI saw it)."""
    r = shell()
    meta(r, 5)
    assert not r.ready and first_answer(r, (messages.Codec.CELLS,)) == "try again"
    assert r.stats.rejected == {"shutting_down": 1}
    cell_meta(r, 5, 0)
    key(r, 5, 0)
    assert r.ready and r.codecs == (messages.Codec.CELLS, messages.Codec.ATLAS)


def test_a_cell_viewer_of_an_origin_without_the_cell_codec_is_refused_once_the_stream_is_there():
    r = shell()
    meta(r, 5)
    key(r, 5, 0)
    assert r.ready and r.codecs == (messages.Codec.ATLAS,)
    assert first_answer(r, (messages.Codec.CELLS,)) == "UNSUPPORTED_VERSION"


def test_a_new_epoch_is_not_ready_until_its_first_frame():
    r = relay()
    meta(r, 5)
    cell_meta(r, 5, 0)
    key(r, 5, 0)
    assert r.ready
    meta(r, 6)                                         # the origin restarted: its cells.meta is still on the way
    assert not r.ready and r.codecs == (messages.Codec.ATLAS,)
    cell_meta(r, 6, 0)
    key(r, 6, 0)
    assert r.ready and r.codecs == (messages.Codec.CELLS, messages.Codec.ATLAS)
