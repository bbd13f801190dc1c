"""``flatcloud relay --nats URL``: serve viewers the origin's stream from NATS JetStream (the relay is flatcloud.server.fanout.relay)."""

from __future__ import annotations

import asyncio

from flatcloud.commands import args as a


def add_arguments(p) -> None:
    from flatcloud.commands.args import add_nats_arguments

    add_nats_arguments(p, required=True)
    p.add_argument("--nats-verify-key", metavar="FILE", help="the origin's Ed25519 public key (PEM): messages it did not sign are "
                   "dropped and counted; without it anyone who may publish on the weather's subjects feeds the viewers")
    a.add_viewer_server_arguments(p, 8766)


def run(args) -> int:
    from flatcloud.core.errors import require_extra

    require_extra("relay", "nats")
    from flatcloud.server.fanout.nats_stream import NatsOptions, check_weather
    from flatcloud.server.fanout.relay_ops import run_relay

    opts, weather = NatsOptions.from_args(args), check_weather(args.weather)
    tokens, context = a.viewer_server_options(args)
    verifier = None
    if args.nats_verify_key:
        require_extra("relay", "cryptography")
        from flatcloud.server.fanout.signing import Verifier

        verifier = Verifier(args.nats_verify_key)
    return asyncio.run(run_relay(opts, weather, host=args.host, port=args.port, tokens=tokens, max_viewers=args.max_viewers,
                                 max_per_ip=args.max_per_ip, ssl_context=context, ops_host=args.ops_host, ops_port=args.ops_port,
                                 port_file=args.port_file, verifier=verifier))
