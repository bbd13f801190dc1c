"""``flatcloud replay FILE.mcap``: serve a recording as a daemon (no OpenCL; the replay is flatcloud.server.replay)."""

from __future__ import annotations

import asyncio

from flatcloud.commands import args as a
from flatcloud.proto import limits


def add_arguments(p) -> None:
    p.add_argument("recording", metavar="FILE.mcap", nargs="?", help="a recording made by flatcloud record (default: the built-in "
                   "recording of the built-in scene)")
    p.add_argument("--speed", type=a.real(0, 1000, lo_open=True), default=1.0, help="times the scene's tick rate (default 1)")
    p.add_argument("--loop", action="store_true", help="at the end start over (a new epoch: viewers resync); else hold the last tick")
    p.add_argument("--from", dest="from_tick", type=a.ticks, metavar="TICK", help="start at this tick (default: the first recorded)")
    p.add_argument("--zstd-level", type=a.integer(limits.MIN_ZSTD_LEVEL, limits.MAX_ZSTD_LEVEL), default=1,
                   help=f"zstd level of the rebuilt atlas frames, {limits.MIN_ZSTD_LEVEL}..{limits.MAX_ZSTD_LEVEL} (default 1)")
    a.add_viewer_server_arguments(p, 8765)


def run(args) -> int:
    from flatcloud.server.fanout.relay_ops import run_frame_server
    from flatcloud.server.replay.service import ReplayOps, ReplayService

    from flatcloud.testing.daemon import builtin_recording

    tokens, context = a.viewer_server_options(args)
    service = ReplayService(args.recording or builtin_recording(), args.host, args.port, speed=args.speed, loop=args.loop, from_tick=args.from_tick,
                            tokens=tokens, max_viewers=args.max_viewers, max_per_ip=args.max_per_ip, ssl=context,
                            zstd_level=args.zstd_level)
    return asyncio.run(run_frame_server(service, ReplayOps, host=args.host, port=args.port, ops_host=args.ops_host,
                                        ops_port=args.ops_port, port_file=args.port_file))
