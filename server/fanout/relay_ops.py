"""A relay's operations endpoints (``/healthz``, ``/metrics``) and ``flatcloud relay``'s entry point."""

from __future__ import annotations

import logging
import time

from flatcloud.core.errors import CannotListen
from flatcloud.server.fanout.nats_stream import CODEC_TOKENS, NatsOptions
from flatcloud.server.fanout.relay import RelayService
from flatcloud.server.fanout.ring import CODECS
from flatcloud.server.serve.access import Tokens
from flatcloud.server.serve.daemon import guard_accept_errors, start_ops, until_stopped, write_port_file
from flatcloud.server.serve.ops import OpsServer, viewer_families

log = logging.getLogger("flatcloud.relay")


class RelayCollector:
    def __init__(self, relay: RelayService) -> None:
        self.relay = relay

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        r, st, rs = self.relay, self.relay.stats, self.relay.relay_stats
        yield GaugeMetricFamily("flatcloud_viewers", "Viewers connected", value=len(r.viewers))
        yield GaugeMetricFamily("flatcloud_tick", "Newest tick held", value=r.newest or 0)
        yield GaugeMetricFamily("flatcloud_relay_nats_connected", "1 while connected to NATS", value=int(r.nats_connected))
        yield CounterMetricFamily("flatcloud_relay_frames_received", "Frames received from NATS", value=rs.received)
        yield CounterMetricFamily("flatcloud_relay_bytes_received", "Frame bytes received from NATS", value=rs.received_bytes)
        per_codec = CounterMetricFamily("flatcloud_relay_codec_bytes_received", "Frame bytes received from NATS per codec",
                                        labels=["codec"])
        for codec in CODECS:
            per_codec.add_metric([CODEC_TOKENS[codec]], rs.codec_bytes.get(codec, 0))
        yield per_codec
        yield CounterMetricFamily("flatcloud_relay_gaps", "Times the chain of deltas broke (waited for a keyframe)", value=rs.gaps)
        yield CounterMetricFamily("flatcloud_relay_epochs", "Origin restarts seen", value=rs.epochs)
        yield CounterMetricFamily("flatcloud_relay_slow_consumer_drops", "Messages nats-py dropped while the relay was behind",
                                  value=rs.slow_consumer)
        yield CounterMetricFamily("flatcloud_relay_recoveries", "Reads of the stream's last values", value=rs.recoveries)
        dropped = CounterMetricFamily("flatcloud_relay_dropped", "NATS messages refused (signature, headers, kind)", labels=["reason"])
        for reason in ("signature", "headers", "kind"):
            dropped.add_metric([reason], rs.dropped.get(reason, 0))
        yield dropped
        yield from viewer_families(st, r.viewers)


class RelayOps(OpsServer):
    """/healthz and /metrics for a relay: the daemon's endpoints over the relay's figures."""

    STALL_S = 5.0

    def __init__(self, relay: RelayService, host: str, port: int) -> None:
        from prometheus_client import CollectorRegistry

        super().__init__(relay, host, port)
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(RelayCollector(relay))

    def healthy(self) -> tuple[bool, str]:
        r = self.service
        if not r.nats_connected:
            return False, "NATS disconnected"
        if not r.ready:
            return False, "no stream from the origin yet"
        period = 1.0 / r.scene.tick_hz
        limit = max(self.STALL_S, 20 * period)
        age = time.monotonic() - r.relay_stats.last_frame_at
        if age > limit:
            return False, f"stream stalled: last frame {age:.1f} s ago (limit {limit:.1f} s)"
        return True, f"ok tick {r.newest} epoch {r.epoch} viewers {len(r.viewers)}"


async def run_relay(nats: NatsOptions, weather: str, *, host: str, port: int, tokens: Tokens | None, max_viewers: int,
                    max_per_ip: int, ssl_context, ops_host: str, ops_port: int | None, port_file: str | None,
                    verifier=None) -> int:
    """``flatcloud relay``: serve until SIGINT/SIGTERM."""
    relay = RelayService(nats, weather, host, port, tokens=tokens, max_viewers=max_viewers, max_per_ip=max_per_ip, ssl=ssl_context,
                         verifier=verifier)
    return await run_frame_server(relay, RelayOps, host=host, port=port, ops_host=ops_host, ops_port=ops_port, port_file=port_file)


async def run_frame_server(service, ops_class, *, host: str, port: int, ops_host: str, ops_port: int | None,
                           port_file: str | None) -> int:
    """Start ``service`` (a relay or a replay) and its endpoints (``ops_class``), write the port file, serve until
    SIGINT/SIGTERM, stop.  Raises :class:`CannotListen` when an address cannot be bound."""
    guard_accept_errors(service.stats, log)
    try:
        await service.start()
    except OSError as exc:
        await service.stop()
        raise CannotListen(f"cannot serve on {host}:{port}: {exc}") from None
    except BaseException:
        await service.stop()
        raise
    ops = None
    try:
        ops = await start_ops(ops_class(service, ops_host, ops_port) if ops_port is not None else None, ops_host, ops_port)
        write_port_file(port_file, service.port, ops)
        await until_stopped()
        log.info("signal received: shutting down")
    finally:
        await service.stop()
        if ops is not None:
            await ops.stop()
    return 0
