"""``flatcloud record URL --out FILE.mcap``: write the stream a viewer receives to a recording (flatcloud/recording).

It records the cell stream where the origin offers it, else the atlas stream; ``--ticks N`` and ``--until TICK``
count as ``watch`` does.  Without either it records until SIGINT/SIGTERM, and the file is finished properly then.
"""

from __future__ import annotations

import asyncio
import signal

from flatcloud.commands import args as a
from flatcloud.core.errors import BadInput, Failure


def add_arguments(p) -> None:
    p.add_argument("url", nargs="+", help="server address, e.g. ws://127.0.0.1:8765; several (an origin and relays): fail over between them")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="the recording (MCAP; written in place, readable even if cut off)")
    p.add_argument("--ticks", type=a.ticks, help="stop once this many ticks past the first frame are recorded (as watch counts)")
    p.add_argument("--until", type=a.ticks, metavar="TICK", help="stop once tick TICK is recorded")
    p.add_argument("--keyframe-every", type=a.integer(1, 1_000_000), metavar="N",
                   help="ticks between seek points (the recorder's own keyframes; default about 5 s of weather)")
    p.add_argument("--codec", choices=("auto", "atlas", "cells"), default="auto",
                   help="record the cell stream (default auto: where the origin offers it) or the atlas stream")
    p.add_argument("--name", default="record", help="viewer name in the server's logs")
    p.add_argument("--token", default="", help="access token, if the server asks for one")
    p.add_argument("--no-reconnect", action="store_true", help="exit when the connection drops instead of reconnecting")


async def record(args) -> int:
    from flatcloud.client.session import CODEC_NAMES
    from flatcloud.client.watch import CONNECTION_ERRORS, unreachable
    from flatcloud.recording.recorder import record as record_stream

    if not args.out.endswith(".mcap"):
        raise BadInput(f"{args.out}: recordings are .mcap files")
    a.writable(args.out, "--out")
    urls = a.server_urls(args.url)
    task = asyncio.ensure_future(record_stream(urls, args.out, ticks=args.ticks, until=args.until, keyframe_every=args.keyframe_every,
                                               token=args.token, codecs=CODEC_NAMES[args.codec], name=args.name,
                                               reconnect=not args.no_reconnect))
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):       # stop cleanly: the file gets its index
        loop.add_signal_handler(sig, task.cancel)
    try:
        stats = await task
    except asyncio.CancelledError:
        from pathlib import Path

        print(f"stopped: {args.out} finished" if Path(args.out).exists() else "stopped before any frame: nothing recorded")
        return 0
    except CONNECTION_ERRORS as exc:
        raise unreachable(urls[0], exc) from None
    if not stats.frames:
        raise Failure("the server closed the stream before sending any frame: nothing recorded")
    span = (stats.last or 0) - (stats.first or 0)
    print(f"recorded ticks {stats.first}..{stats.last} ({stats.codec} codec): {stats.frames} frames, {stats.seek_points} seek points "
          f"({stats.own_keyframes} made here), {stats.file_bytes} B ({stats.file_bytes / max(1, span):.0f} B per tick), "
          f"{stats.hash_mismatches} hash mismatches -> {args.out}")
    return 0


def run(args) -> int:
    return asyncio.run(record(args))
