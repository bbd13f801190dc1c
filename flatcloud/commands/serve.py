"""``flatcloud serve``: the headless weather daemon (flags and checks; the daemon is flatcloud.server.serve.daemon)."""

from __future__ import annotations

import asyncio

from flatcloud.commands import args as a
from flatcloud.core.errors import BadInput
from flatcloud.proto import limits


def add_arguments(p) -> None:
    p.add_argument("scene", nargs="?", help="scene TOML file (default: the built-in scene)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=a.port, default=8765, help="port (default 8765; 0 picks a free one and logs it)")
    p.add_argument("--zstd-level", type=a.integer(limits.MIN_ZSTD_LEVEL, limits.MAX_ZSTD_LEVEL), default=1,
                   help=f"zstd level of keyframes and deltas, {limits.MIN_ZSTD_LEVEL}..{limits.MAX_ZSTD_LEVEL} (default 1)")
    p.add_argument("--ticks", type=a.ticks, default=None, help="stop after this many ticks (default: run until SIGINT/SIGTERM)")
    p.add_argument("--max-viewers", type=a.integer(1, 1 << 20), default=limits.MAX_VIEWERS,
                   help=f"viewers served at once (default {limits.MAX_VIEWERS})")
    p.add_argument("--checkpoint", metavar="DIR", help="write checkpoints here and resume from the newest valid one on start")
    p.add_argument("--checkpoint-every", type=a.integer(1, a.MAX_TICKS), default=100,
                   help="ticks between checkpoints (default 100; one more on shutdown)")
    p.add_argument("--fresh", action="store_true", help="start over at tick 0 when no checkpoint in DIR can be resumed (the "
                   "files are kept); without it such a directory is refused")
    p.add_argument("--checkpoint-key", metavar="FILE", help="key file (16+ random bytes, mode 600, outside DIR): checkpoints carry a "
                   "keyed checksum and files without it are refused")
    p.add_argument("--token-file", help="TOML file with viewer = [...] and admin = [...] tokens; without it anyone may watch")
    p.add_argument("--tls-cert", help="certificate chain (PEM) to serve wss://")
    p.add_argument("--tls-key", help="private key (PEM) of --tls-cert")
    p.add_argument("--max-per-ip", type=a.integer(1, 1 << 20), default=limits.MAX_PER_IP,
                   help=f"connections at once from one address (default {limits.MAX_PER_IP})")
    p.add_argument("--ops-port", type=a.port, help="serve /healthz and Prometheus /metrics on this port (off by default; 0 picks one)")
    p.add_argument("--ops-host", default="127.0.0.1", help="address of the operations endpoints (default 127.0.0.1)")
    p.add_argument("--log-format", choices=("text", "json"), default="text", help="log lines as text (default) or one JSON object each")
    p.add_argument("--port-file", help="once serving, write the WebSocket port (and on a second line the ops port) to this file")
    p.add_argument("--codecs", choices=("cells,atlas", "atlas", "cells"), default="cells,atlas",
                   help="codecs offered to viewers: cells (the automaton's cloud cells, viewers smooth), atlas (the smoothed "
                        "atlas); default both, cells picked for viewers that accept it (viewers that list none get atlas)")
    p.add_argument("--wait-viewers", type=a.integer(0, limits.MAX_VIEWERS), default=0, metavar="K",
                   help="hold the first tick until K viewers are streaming (default 0: tick at once)")
    p.add_argument("--wait-timeout", type=a.real(0, 3600, lo_open=True), default=30.0, metavar="SECONDS",
                   help="with --wait-viewers: start ticking anyway after this long (default 30)")
    from flatcloud.server.fanout.publisher import DEFAULT_KEYFRAME_EVERY, DEFAULT_RETENTION_S
    from flatcloud.commands.args import add_nats_arguments

    add_nats_arguments(p, required=False)
    p.add_argument("--nats-keyframe-every", type=a.integer(1, 100_000), default=DEFAULT_KEYFRAME_EVERY,
                   help=f"--nats: publish a keyframe (the relays' joiners start there) every N ticks (default {DEFAULT_KEYFRAME_EVERY})")
    p.add_argument("--nats-signing-key", metavar="FILE", help="--nats: Ed25519 private key (PEM, mode 600) the origin signs every "
                   "message with; relays given its public key accept nothing else (server/fanout/signing.py)")
    p.add_argument("--nats-retention", type=a.real(1, 86400), default=DEFAULT_RETENTION_S,
                   help=f"--nats: seconds the stream keeps frames (default {DEFAULT_RETENTION_S:g})")


def run(args) -> int:
    from flatcloud.server.serve import daemon
    from flatcloud.server.serve.access import Tokens
    from flatcloud.server.sim.scene import load_scene

    if args.log_format == "json":
        daemon.use_json_logs()
    # Everything the user gave is checked before anything starts (exit 2); only binding gives exit 4.
    scene = load_scene(args.scene)
    a.writable(args.port_file, "--port-file")
    a.directory(args.checkpoint, "--checkpoint")
    checkpoint_key = None
    if args.checkpoint_key:
        from flatcloud.server.serve.checkpoint import load_key

        if not args.checkpoint:
            raise BadInput("--checkpoint-key goes with --checkpoint DIR")
        checkpoint_key = load_key(args.checkpoint_key, args.checkpoint)
    if args.nats_signing_key and not args.nats:
        raise BadInput("--nats-signing-key goes with --nats URL")
    if args.fresh and not args.checkpoint:
        raise BadInput("--fresh goes with --checkpoint DIR")
    tokens = Tokens.load(args.token_file) if args.token_file else None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise BadInput("--tls-cert and --tls-key go together")
    context = daemon.tls_context(args.tls_cert, args.tls_key) if args.tls_cert else None
    publisher = None
    if args.nats:
        from flatcloud.core.errors import require_extra

        require_extra("relay", "nats")
        from flatcloud.server.fanout.publisher import FramePublisher
        from flatcloud.server.fanout.nats_stream import NatsOptions, check_weather

        opts, weather = NatsOptions.from_args(args), check_weather(args.weather)
        if args.nats_keyframe_every / scene.tick_hz >= args.nats_retention:
            raise BadInput(f"--nats-keyframe-every {args.nats_keyframe_every} ticks at {scene.tick_hz:g} Hz outlasts --nats-retention "
                           f"{args.nats_retention:g} s: the retained keyframe would age out")

        signer = None
        if args.nats_signing_key:
            require_extra("relay", "cryptography")
            from flatcloud.server.fanout.signing import Signer

            signer = Signer(args.nats_signing_key)

        def publisher(service):
            return FramePublisher(service, opts, weather, args.nats_keyframe_every, args.nats_retention, signer)
    return asyncio.run(daemon.run_daemon(
        scene, host=args.host, port=args.port, zstd_level=args.zstd_level, max_ticks=args.ticks, max_viewers=args.max_viewers,
        max_per_ip=args.max_per_ip, tokens=tokens, ssl_context=context, checkpoint_dir=args.checkpoint,
        checkpoint_every=args.checkpoint_every, checkpoint_key=checkpoint_key, scene_was_given=args.scene is not None,
        ops_host=args.ops_host, ops_port=args.ops_port, port_file=args.port_file, publisher=publisher,
        codecs=codecs_from(args.codecs), wait_viewers=args.wait_viewers, wait_timeout_s=args.wait_timeout, fresh=args.fresh))


def codecs_from(text: str) -> tuple:
    from flatcloud.proto.messages import Codec

    return tuple(Codec[name.upper()] for name in text.split(","))
