"""Relays trust only their origin: rogue publishers on a real nats-server, signatures, frame kinds, epochs, bounded logs.

The rogue is a plain nats-py client with publish rights on the weather's subjects (what any client has on a
NATS without auth).  Each case is something such a client could do to every relay viewer before.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import numpy as np
import pytest

from helpers import offline_atlases, small_scene, wait_for

pytest.importorskip("nats")
pytest.importorskip("cryptography")

from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402

from flatcloud.client.session import StreamViewer  # noqa: E402
from flatcloud.proto import messages  # noqa: E402
from flatcloud.server.encode.encoder import DeltaEncoder  # noqa: E402
from flatcloud.server.fanout.nats_stream import H_BASE, H_EPOCH, H_TICK, H_WEATHER, NatsOptions, subject  # noqa: E402
from flatcloud.server.fanout.relay import RelayService  # noqa: E402
from fanout_helpers import start_origin, stop_origin  # noqa: E402
from flatcloud.server.fanout.signing import H_SIGNATURE, Signer, SigningKeyError, Verifier, signed_bytes, write_key_pair  # noqa: E402

WEATHER = "rogue"
TICK_HZ = 20.0


def key_pair(folder, name="origin", make=None):
    return write_key_pair(folder, name, make() if make is not None else None)


# -- the signature itself -------------------------------------------------------------------

def test_a_signature_covers_subject_headers_and_payload(tmp_path):
    key, pub = key_pair(tmp_path)
    signer, verifier = Signer(key), Verifier(pub)
    headers = signer.headers("flatcloud.w.atlas.delta.8", {H_EPOCH: "3", H_TICK: "8", H_BASE: "7", H_WEATHER: "0"}, b"frame")
    assert verifier.why_not("flatcloud.w.atlas.delta.8", headers, b"frame") is None
    assert verifier.why_not("flatcloud.w.atlas.delta.9", headers, b"frame") == "a signature that does not verify"
    assert verifier.why_not("flatcloud.w.atlas.delta.8", {**headers, H_EPOCH: "4"}, b"frame") == "a signature that does not verify"
    assert verifier.why_not("flatcloud.w.atlas.delta.8", headers, b"frame!") == "a signature that does not verify"
    assert verifier.why_not("flatcloud.w.atlas.delta.8", {**headers, H_SIGNATURE: "***"}, b"frame") == "a signature that is not base64"
    assert verifier.why_not("flatcloud.w.atlas.delta.8", {H_EPOCH: "3"}, b"frame") == "no signature"
    other_key, other_pub = key_pair(tmp_path, "other")
    assert Verifier(other_pub).why_not("flatcloud.w.atlas.delta.8", headers, b"frame") == "a signature that does not verify"
    assert signed_bytes("s", {H_TICK: "1"}, b"x") != signed_bytes("s", {H_EPOCH: "1"}, b"x")     # fields keep their places


def test_key_files_are_checked(tmp_path):
    key, pub = key_pair(tmp_path)
    key.chmod(0o644)
    with pytest.raises(SigningKeyError, match="readable or writable by others .*chmod 600"):
        Signer(key)
    key.chmod(0o600)
    with pytest.raises(SigningKeyError, match="not an unencrypted PEM private key"):
        Signer(pub)
    with pytest.raises(SigningKeyError, match="not a PEM public key"):
        Verifier(key)
    with pytest.raises(SigningKeyError, match="no such verify key file"):
        Verifier(tmp_path / "missing.pub")
    ec_key, ec_pub = key_pair(tmp_path, "ec", lambda: ec.generate_private_key(ec.SECP256R1()))
    with pytest.raises(SigningKeyError, match="the signing key is Ed25519"):
        Signer(ec_key)
    with pytest.raises(SigningKeyError, match="not an Ed25519 public key"):
        Verifier(ec_pub)


# -- a real nats-server, an origin, a relay, a rogue ------------------------------------------

async def rogue(url):
    import nats

    return await nats.connect(url)


def forged_keyframe(scene, tick):
    """A keyframe of a cloudless sky with a correct atlas hash: what a viewer would apply and show."""
    enc = DeltaEncoder(scene.layout, 1)
    enc.push(tick, np.zeros(scene.layout.shape, scene.layout.dtype))
    return enc.frame_for(None).data


class Watch:
    """A relay viewer that checks every frame against the offline run."""

    def __init__(self, url, offline):
        self.viewer, self.offline, self.ticks, self.wrong = StreamViewer(url, "watch"), offline, [], []
        self.task = asyncio.create_task(self._run())

    async def _run(self):
        async for u in self.viewer.updates():
            if not u.hash_ok or not np.array_equal(self.viewer.replica.atlas, self.offline[u.tick]):
                self.wrong.append(u.tick)
            self.ticks.append(u.tick)

    @property
    def tick(self):
        if self.task.done():
            raise AssertionError(f"the viewer stopped: {self.task.exception()!r}")
        return self.ticks[-1] if self.ticks else -1


@contextlib.asynccontextmanager
async def rigged(scene, url, offline=None, signer=None, verifier=None):
    """An origin and a relay on ``url``'s nats-server, a rogue client there and (with ``offline``) a relay viewer
    that has applied a few ticks: (origin, relay, rogue, viewer or None)."""
    svc, pub = await start_origin(scene, url, weather=WEATHER, signer=signer)
    relay = RelayService(NatsOptions((url,)), WEATHER, port=0, verifier=verifier)
    await relay.start()
    nc = await rogue(url)
    try:
        await wait_for(lambda: relay.ready)
        watch = None
        if offline is not None:
            watch = Watch(relay.url, offline)
            await wait_for(lambda: watch.tick >= 5)
        yield svc, relay, nc, watch
    finally:
        await nc.close()
        await relay.stop()
        await stop_origin(svc, pub)


def test_a_signed_relay_drops_a_rogue_keyframe_meta_and_error(tmp_path, nats_server, caplog):
    scene = small_scene(TICK_HZ)
    key, pub_key = key_pair(tmp_path)
    offline = offline_atlases(scene, 400)

    async def main():
        async with rigged(scene, nats_server.url, offline, Signer(key), Verifier(pub_key)) as (svc, relay, nc, watch):
            epoch, t = str(relay.epoch), relay.newest + 2
            attacks = [
                (subject(WEATHER, "atlas", "key"), {H_EPOCH: epoch, H_TICK: str(t), H_WEATHER: "0"}, forged_keyframe(scene, t)),
                (subject(WEATHER, "meta"), {H_EPOCH: str(2**62 - 2), H_TICK: str(t)}, messages.encode(messages.SceneUpdate(t, svc.summary()))),
                (subject(WEATHER, "atlas", "key"), {H_EPOCH: epoch, H_TICK: str(t), H_WEATHER: "0"},
                 messages.encode(messages.Error(messages.ErrorCode.UNAUTHORIZED, "bye"))),
            ]
            js = nc.jetstream()
            for subj, headers, data in attacks:
                await js.publish(subj, data, headers={**headers, H_SIGNATURE: "A" * 86 + "=="})     # with a made-up signature
                await nc.publish(subj, data, headers=headers)                               # and without one
            await wait_for(lambda: relay.relay_stats.dropped.get("signature", 0) >= 6)
            seen = watch.tick
            await wait_for(lambda: watch.tick >= seen + 10)
            return watch, relay.epoch, svc.epoch, dict(relay.relay_stats.dropped)

    with caplog.at_level(logging.WARNING, logger="flatcloud.relay"):
        watch, relay_epoch, origin_epoch, dropped = asyncio.run(main())
    assert watch.wrong == [] and relay_epoch == origin_epoch
    assert dropped["signature"] >= 6 and set(dropped) == {"signature"}
    assert "has no signature (not the origin's): dropped" in caplog.text
    assert "has a signature that does not verify (not the origin's): dropped" in caplog.text


def test_an_unsigned_relay_never_forwards_an_error_or_a_mislabelled_frame(tmp_path, nats_server):
    scene = small_scene(TICK_HZ)
    offline = offline_atlases(scene, 400)

    async def main():
        async with rigged(scene, nats_server.url, offline) as (svc, relay, nc, watch):
            epoch, t = str(relay.epoch), relay.newest + 1
            error = messages.encode(messages.Error(messages.ErrorCode.UNAUTHORIZED, "you are not welcome"))
            await nc.publish(subject(WEATHER, "atlas", "key"), error, headers={H_EPOCH: epoch, H_TICK: str(t), H_WEATHER: "0"})
            await nc.publish(subject(WEATHER, "atlas", "delta", t), error,
                             headers={H_EPOCH: epoch, H_TICK: str(t), H_BASE: str(t - 1), H_WEATHER: "0"})
            key_as_delta = forged_keyframe(scene, t)
            await nc.publish(subject(WEATHER, "atlas", "delta", t), key_as_delta,
                             headers={H_EPOCH: epoch, H_TICK: str(t), H_BASE: str(t - 1), H_WEATHER: "0"})
            await nc.publish(subject(WEATHER, "atlas", "key"), forged_keyframe(scene, t + 5),      # its ticks are not the headers'
                             headers={H_EPOCH: epoch, H_TICK: str(t + 4), H_WEATHER: "0"})
            await wait_for(lambda: relay.relay_stats.dropped.get("kind", 0) >= 4)
            seen = watch.tick
            await wait_for(lambda: watch.tick >= seen + 10)
            return watch, dict(relay.relay_stats.dropped)

    watch, dropped = asyncio.run(main())
    assert watch.wrong == [] and dropped == {"kind": 4}


def test_epochs_grow_across_restarts_whatever_the_clock_and_an_old_meta_replayed_is_ignored(tmp_path, nats_server):
    scene = small_scene(TICK_HZ)
    key, pub_key = key_pair(tmp_path)
    checkpoints = str(tmp_path / "ckpt")

    async def main():
        import nats

        captured: list = []
        nc = await nats.connect(nats_server.url)

        async def keep(msg):
            if not captured:
                captured.append((msg.subject, dict(msg.headers or {}), msg.data))
        await nc.subscribe(subject(WEATHER, "meta"), cb=keep)
        relay = RelayService(NatsOptions((nats_server.url,)), WEATHER, port=0, verifier=Verifier(pub_key))
        svc, pub = await start_origin(scene, nats_server.url, weather=WEATHER, signer=Signer(key), checkpoint_dir=checkpoints)
        await relay.start()
        try:
            await wait_for(lambda: relay.ready and captured)
            first = relay.epoch
            await stop_origin(svc, pub)
            # restarted with its clock an hour behind: a clock epoch would be older, the counter is newer
            svc, pub = await start_origin(scene, nats_server.url, weather=WEATHER, signer=Signer(key), checkpoint_dir=checkpoints,
                                           epoch_shift_us=-3600 * 10**6)
            await wait_for(lambda: relay.epoch == svc.epoch)
            second = relay.epoch
            stale = relay.relay_stats.stale
            subj, headers, data = captured[0]                  # authentic, signed, of the first epoch
            await nc.publish(subj, data, headers=headers)
            await wait_for(lambda: relay.relay_stats.stale > stale)
            await asyncio.sleep(0.3)
            return first, second, relay.epoch, relay.relay_stats.epochs
        finally:
            await nc.close()
            await relay.stop()
            await stop_origin(svc, pub)

    first, second, after, restarts = asyncio.run(main())
    assert second == first + 1 and after == second and restarts == 1


def test_junk_on_nats_is_logged_at_a_bounded_rate(tmp_path, nats_server, caplog):
    scene = small_scene(TICK_HZ)

    async def main():
        async with rigged(scene, nats_server.url) as (svc, relay, nc, _):
            for n in range(2000):
                await nc.publish(subject(WEATHER, "atlas", "delta", n), b"junk %d" % n, headers={"X": "1"} if n % 2 else None)
            await nc.flush()
            await wait_for(lambda: relay.relay_stats.dropped.get("headers", 0) >= 2000)
            return dict(relay.relay_stats.dropped)

    with caplog.at_level(logging.INFO, logger="flatcloud.relay"):
        dropped = asyncio.run(main())
    lines = [r for r in caplog.records if "without valid Flatcloud headers" in r.getMessage()]
    assert dropped == {"headers": 2000} and len(lines) == 5


def test_bench_signing_measures_sign_and_verify_per_message(tmp_path):
    import json

    from flatcloud.commands import main

    out = tmp_path / "signing.json"
    assert main(["bench", "signing", "--repeats", "1", "--batch", "3", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert {r["message"] for r in doc["results"]} >= {"cell delta (sky)", "atlas keyframe (sky)"}
    assert all(r["sign_us"] > 0 and r["verify_us"] > 0 for r in doc["results"]) and doc["tick_verify_us"] > 0
