"""``flatcloud bench signing``: what the origin's Ed25519 signatures cost per NATS message (server/fanout/signing.py).

The origin signs every message it publishes and each relay verifies every message it takes, in their event
loops.  Measured here on messages of the sizes the stream carries (by default a cell delta of the sky, an
atlas delta of the sky and an atlas keyframe of the sky, from proto/README.md's and docs/benchmarks.md's tables), the
median of ``--repeats`` timed batches: sign and verify per message in microseconds, and what that is per
tick for one origin publishing both codecs at 20 Hz.  Prints a table and writes JSON.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path

#: name: bytes of a message of that kind (the sky scene's, docs/benchmarks.md and proto/README.md "Sizes").
SIZES = {"cell delta (sky)": 4_000, "atlas delta (sky)": 118_000, "atlas keyframe (sky)": 150_000, "cell keyframe (sky)": 25_000}


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("--repeats", type=a.integer(1, 1000), default=7, help="timed batches per size (default 7; the median is reported)")
    p.add_argument("--batch", type=a.integer(1, 100_000), default=200, help="messages per batch (default 200)")
    p.add_argument("--out", default="out/bench/signing.json", help="JSON results (default out/bench/signing.json)")
    p.set_defaults(run=run)


def _median_us(fn, batch: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        times.append((time.perf_counter() - t0) / batch * 1e6)
    return statistics.median(times)


def run(args) -> int:
    from flatcloud.bench.sim import _print_table
    from flatcloud.core.errors import require_extra
    from flatcloud.core.files import atomic_write

    require_extra("relay", "cryptography")
    from flatcloud.server.fanout.nats_stream import H_BASE, H_EPOCH, H_TICK, H_WEATHER
    from flatcloud.server.fanout.signing import Signer, Verifier, write_key_pair

    with tempfile.TemporaryDirectory(prefix="flatcloud-signing-") as tmp:
        key, pub = write_key_pair(tmp, "bench")
        signer, verifier = Signer(key), Verifier(pub)
    headers = {H_EPOCH: "1766300000000000", H_TICK: "12345", H_BASE: "12344", H_WEATHER: "12000"}
    rows, results = [], []
    sign: dict[str, float] = {}
    verify: dict[str, float] = {}
    for name, size in SIZES.items():
        data = os.urandom(size)
        subject = "flatcloud.default.atlas.delta.12345"
        signed = signer.headers(subject, headers, data)
        assert verifier.why_not(subject, signed, data) is None
        sign_us = _median_us(lambda: signer.headers(subject, headers, data), args.batch, args.repeats)
        verify_us = _median_us(lambda: verifier.why_not(subject, signed, data), args.batch, args.repeats)
        sign[name], verify[name] = sign_us, verify_us
        results.append({"message": name, "bytes": size, "sign_us": sign_us, "verify_us": verify_us})
        rows.append([name, f"{size:,}", f"{sign_us:.0f}", f"{verify_us:.0f}"])
    _print_table(["message", "bytes", "sign µs (median)", "verify µs (median)"], rows)

    def per_tick(us: dict[str, float]) -> float:
        """One tick of an origin publishing both codecs: a cell delta and an atlas delta, a keyframe of each every 10 ticks."""
        return us["cell delta (sky)"] + us["atlas delta (sky)"] + (us["atlas keyframe (sky)"] + us["cell keyframe (sky)"]) / 10
    tick_sign, tick_verify = per_tick(sign), per_tick(verify)
    print(f"\nper tick of the sky, both codecs, a keyframe every 10 ticks: sign {tick_sign:.0f} µs at the origin, "
          f"verify {tick_verify:.0f} µs at each relay ({tick_sign * 20 / 1e4:.2f} % and {tick_verify * 20 / 1e4:.2f} % of a core at 20 Hz)")
    atomic_write(args.out, lambda t: Path(t).write_text(json.dumps({"benchmark": "signing", "results": results,
                                                                    "tick_sign_us": tick_sign, "tick_verify_us": tick_verify}, indent=2)))
    print(f"wrote {args.out}")
    return 0
