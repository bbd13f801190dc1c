"""``flatcloud watch URL``: a headless viewer without graphics, for operators and tests.

Prints one line per frame applied (tick, kind, bytes, compression ratio,
latency from the server's tick to applied here, hash status) and can write the
replica as a state file.  ``--codec atlas|cells`` forces a codec (default
``auto``: offer both, the cell codec preferred); the summary says which the
server picked and the bytes per tick.  Tick counting: ``--ticks N`` watches N ticks from the
first one received, ``--until T`` stops at the first replica tick >= T.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import statistics
import sys
from collections.abc import AsyncGenerator
from typing import cast

from flatcloud.commands import args as a
from flatcloud.core.errors import BadInput, Failure


def add_codec_argument(p) -> None:
    """``--codec``, shared by ``watch``, ``render`` and ``view``."""
    p.add_argument("--codec", choices=("auto", "atlas", "cells"), default="auto",
                   help="how the server sends the weather: atlas (the smoothed atlas) or cells (the automaton's cloud cells; "
                        "this viewer runs the smoothing); default auto: offer both, cells preferred")


def codecs_of(args) -> tuple:
    from flatcloud.client.session import CODEC_NAMES

    return CODEC_NAMES[getattr(args, "codec", "auto")]


def add_arguments(p) -> None:
    p.add_argument("url", nargs="+", help="server address, e.g. ws://127.0.0.1:8765; several (an origin and relays): fail over between them; "
                                          "or a recording FILE.mcap (its frames as they were received)")
    add_codec_argument(p)
    p.add_argument("--ticks", type=a.ticks, help="stop once the replica is this many ticks past the first frame it got (counted from the join, not from "
                                              "tick 0; --until counts from tick 0)")
    p.add_argument("--until", type=a.ticks, metavar="TICK", help="stop once the replica reaches this tick")
    p.add_argument("--out", metavar="STATE.npz", help="write the replica at the end (atlas, tick, seed, density)")
    p.add_argument("--name", default="watch", help="viewer name in the server's logs")
    p.add_argument("--token", default="", help="access token, if the server asks for one")
    p.add_argument("--quiet", action="store_true", help="no per-tick lines, only the summary")
    p.add_argument("--no-reconnect", action="store_true", help="exit when the connection drops instead of reconnecting")


async def watch(args) -> int:
    from flatcloud.client.session import StreamViewer, Update
    from flatcloud.client.watch import CONNECTION_ERRORS, unreachable

    if args.out and not args.out.endswith(".npz"):
        raise BadInput(f"{args.out}: state files are .npz")
    a.writable(args.out, "--out")
    if len(args.url) == 1 and args.url[0].endswith(".mcap"):
        return await watch_file(args)
    urls = a.server_urls(args.url)
    viewer = StreamViewer(urls, args.name, args.token, reconnect=not args.no_reconnect, codecs=codecs_of(args))
    first = None
    updates: list[Update] = []
    try:
        async with contextlib.aclosing(cast(AsyncGenerator[Update, None], viewer.updates())) as stream:
            async for u in stream:
                first = u.tick if first is None else first
                if not shown(args, u, first, updates):
                    break
    except CONNECTION_ERRORS as exc:
        raise unreachable(viewer.url, exc) from None
    return summarise(args, viewer, updates, first)


def shown(args, u, first: int, updates: list) -> bool:
    """Print one applied frame; False once --ticks / --until are reached."""
    updates.append(u)
    if not args.quiet:
        latency = "" if math.isnan(u.latency_s) else f" latency {u.latency_s * 1e3:6.2f} ms"
        print(f"tick {u.tick:6d} {u.codec:5s} {u.kind:8s} {u.wire_bytes:8d} B  ratio {u.ratio:7.1f}x{latency}  "
              f"hash {'ok' if u.hash_ok else 'MISMATCH'}", flush=True)
    from flatcloud.client.watch import reached

    return not reached(u.tick, first, args.ticks, args.until)


async def watch_file(args) -> int:
    """``watch FILE.mcap``: the recording's frames as the recorder received them, applied to a replica."""
    from flatcloud.recording.format import open_recording
    from flatcloud.recording.playback import Playback, updates as file_updates

    seen = Playback()
    updates: list = []
    first = None
    with open_recording(args.url[0]) as reader:
        for u in file_updates(reader, seen):
            first = u.tick if first is None else first
            if not shown(args, u, first, updates):
                break
    return summarise(args, seen, updates, first)


def summarise(args, viewer, updates: list, first: int | None) -> int:
    """The summary line (and --out); 1 if the replica ended invalid."""
    from flatcloud.client.watch import save_replica

    replica = viewer.replica
    if not updates or replica is None:
        raise Failure("no frame came: the server closed the stream before sending one, or the recording holds none")
    wire = sum(u.wire_bytes for u in updates)
    raw = sum(u.raw_bytes for u in updates)
    lat = [u.latency_s for u in updates if not math.isnan(u.latency_s)]
    bad = sum(not u.hash_ok for u in updates)
    span = updates[-1].tick - updates[0].tick
    per_tick = (wire - updates[0].wire_bytes) / span if span else float("nan")
    print(f"watched ticks {first}..{updates[-1].tick} with the {updates[-1].codec} codec: {len(updates)} frames, "
          f"{per_tick:.0f} B per tick after the first frame ({updates[0].wire_bytes} B), {wire} B for {raw} B of atlas "
          f"(ratio {raw / max(1, wire):.1f}x), median latency {statistics.median(lat) * 1e3 if lat else float('nan'):.2f} ms, "
          f"{bad} hash mismatches, {viewer.resyncs} resyncs, {viewer.reconnects} reconnects; replica at tick {replica.tick} "
          f"{'valid' if replica.valid else 'INVALID'}")
    if args.out:
        save_replica(args.out, viewer)
        print(f"  replica: {args.out}")
    if not replica.valid:
        print("flatcloud: error: the replica ended invalid", file=sys.stderr)
        return 1
    return 0


def run(args) -> int:
    return asyncio.run(watch(args))
