"""``flatcloud relay --nats URL``: serve viewers the origin's stream from NATS JetStream (the relay is flatcloud.server.fanout.relay)."""

from __future__ import annotations

import asyncio

from flatcloud.commands import args as a
from flatcloud.core.errors import BadInput
from flatcloud.proto import limits


def add_arguments(p) -> None:
    from flatcloud.commands.args import add_nats_arguments

    add_nats_arguments(p, required=True)
    p.add_argument("--nats-verify-key", metavar="FILE", help="the origin's Ed25519 public key (PEM): messages it did not sign are "
                   "dropped and counted; without it anyone who may publish on the weather's subjects feeds the viewers")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=a.port, default=8766, help="port for viewers (default 8766; 0 picks a free one and logs it)")
    p.add_argument("--max-viewers", type=a.integer(1, 1 << 20), default=limits.MAX_VIEWERS,
                   help=f"viewers served at once (default {limits.MAX_VIEWERS})")
    p.add_argument("--max-per-ip", type=a.integer(1, 1 << 20), default=limits.MAX_PER_IP,
                   help=f"connections at once from one address (default {limits.MAX_PER_IP})")
    p.add_argument("--token-file", help="TOML file with viewer = [...] tokens (as for serve); without it anyone may watch")
    p.add_argument("--tls-cert", help="certificate chain (PEM) to serve wss://")
    p.add_argument("--tls-key", help="private key (PEM) of --tls-cert")
    p.add_argument("--ops-port", type=a.port, help="serve /healthz and Prometheus /metrics on this port (off by default; 0 picks one)")
    p.add_argument("--ops-host", default="127.0.0.1", help="address of the operations endpoints (default 127.0.0.1)")
    p.add_argument("--log-format", choices=("text", "json"), default="text", help="log lines as text (default) or one JSON object each")
    p.add_argument("--port-file", help="once serving, write the WebSocket port (and on a second line the ops port) to this file")


def run(args) -> int:
    from flatcloud.core.errors import require_extra

    require_extra("relay", "nats")
    from flatcloud.server.serve import daemon
    from flatcloud.server.serve.access import Tokens
    from flatcloud.server.fanout.nats_stream import NatsOptions, check_weather
    from flatcloud.server.fanout.relay_ops import run_relay

    if args.log_format == "json":
        daemon.use_json_logs()
    opts, weather = NatsOptions.from_args(args), check_weather(args.weather)
    a.writable(args.port_file, "--port-file")
    tokens = Tokens.load(args.token_file) if args.token_file else None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise BadInput("--tls-cert and --tls-key go together")
    context = daemon.tls_context(args.tls_cert, args.tls_key) if args.tls_cert else None
    verifier = None
    if args.nats_verify_key:
        require_extra("relay", "cryptography")
        from flatcloud.server.fanout.signing import Verifier

        verifier = Verifier(args.nats_verify_key)
    return asyncio.run(run_relay(opts, weather, host=args.host, port=args.port, tokens=tokens, max_viewers=args.max_viewers,
                                 max_per_ip=args.max_per_ip, ssl_context=context, ops_host=args.ops_host, ops_port=args.ops_port,
                                 port_file=args.port_file, verifier=verifier))
