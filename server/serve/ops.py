"""Operations endpoints on their own port: ``GET /healthz`` and Prometheus ``GET /metrics``.

Metrics are read from the service when scraped (a custom collector), so the
tick pays nothing for them.  ``/healthz`` answers 200 while the tick loop is
alive (a tick within the last ``STALL_PERIODS`` periods) and 503 otherwise.
"""

from __future__ import annotations

import asyncio
import logging
import time

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, SummaryMetricFamily

log = logging.getLogger("flatcloud.server")

STALL_PERIODS = 20
MAX_REQUEST_BYTES = 8192
REQUEST_TIMEOUT_S = 5.0


class ServiceCollector:
    def __init__(self, service) -> None:
        self.service = service

    def collect(self):
        svc, st = self.service, self.service.stats
        yield CounterMetricFamily("flatcloud_ticks", "Ticks simulated since start", value=st.ticks)
        yield CounterMetricFamily("flatcloud_tick_overruns", "Ticks that took longer than the tick period", value=st.overruns)
        recent = sorted(st.tick_s)
        s = SummaryMetricFamily("flatcloud_tick_seconds", "Wall time of recent ticks (simulation, atlas, encode)")
        s.add_metric([], count_value=st.ticks, sum_value=st.tick_s_total)
        yield s
        q = GaugeMetricFamily("flatcloud_tick_seconds_quantile", "Quantiles of the last ticks' wall time", labels=["quantile"])
        for p in (0.5, 0.9, 0.99, 1.0):
            if recent:
                q.add_metric([str(p)], recent[min(len(recent) - 1, int(p * len(recent)))])
        yield q
        stage_t = CounterMetricFamily("flatcloud_stage_device_seconds", "Device time per pipeline stage", labels=["stage"])
        stage_n = CounterMetricFamily("flatcloud_stage_launches", "Kernels and copies enqueued per stage", labels=["stage"])
        for name, stats in svc.pipeline.stats.items():
            stage_t.add_metric([name], stats.device_s)
            stage_n.add_metric([name], stats.launches)
        yield stage_t
        yield stage_n
        yield GaugeMetricFamily("flatcloud_viewers", "Viewers connected", value=len(svc.viewers))
        yield GaugeMetricFamily("flatcloud_tick", "Newest tick", value=svc.tick or 0)
        yield from viewer_families(st, svc.viewers)
        yield CounterMetricFamily("flatcloud_checkpoint_failures", "Checkpoint writes that failed (each retried at the next)",
                                  value=st.checkpoint_failures)
        enc = svc.encoder.stats
        yield CounterMetricFamily("flatcloud_encode_seconds", "Time spent encoding keyframes and deltas", value=enc.encode_s)
        yield CounterMetricFamily("flatcloud_encodes", "Frames encoded (shared by all viewers at one baseline)", value=enc.deltas + enc.keyframes)


def viewer_families(st, viewers):
    """The viewers' metrics every server of viewers reports alike (the daemon's, a relay's, a replay's)."""
    yield CounterMetricFamily("flatcloud_connections", "Viewers accepted since start", value=st.connects)
    yield CounterMetricFamily("flatcloud_bytes_sent", "Frame bytes sent to viewers", value=st.bytes_sent + sum(v.bytes_sent for v in viewers))
    yield CounterMetricFamily("flatcloud_frames_skipped", "Ticks viewers skipped (latest-only mailbox)",
                              value=st.skipped + sum(v.skipped for v in viewers))
    yield CounterMetricFamily("flatcloud_keyframes_sent", "Keyframes sent", value=st.keyframes + sum(v.keyframes_sent for v in viewers))
    yield CounterMetricFamily("flatcloud_resyncs", "Keyframes viewers asked for (hash mismatch or reconnect)", value=st.resyncs)
    rej = CounterMetricFamily("flatcloud_rejections", "Connections or requests refused", labels=["reason"])
    for reason, n in sorted(st.rejected.items()):
        rej.add_metric([reason], n)
    yield rej


class OpsServer:
    def __init__(self, service, host: str, port: int) -> None:
        self.service, self.host, self.port = service, host, port
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(ServiceCollector(service))
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        self._server = server = await asyncio.start_server(self._handle, self.host, self.port)
        self.port = server.sockets[0].getsockname()[1]
        log.info("operations endpoints on http://%s:%d/healthz and /metrics", self.host, self.port)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def healthy(self) -> tuple[bool, str]:
        """(serving, one line): "failed …" when the tick loop stopped, "stalled …" when it is late,
        "degraded …" (still 200) while checkpoints fail, else "ok …"."""
        svc = self.service
        if svc.failure is not None:
            return False, f"failed: {svc.failure}"
        age = time.monotonic() - svc.stats.last_tick_at
        limit = STALL_PERIODS / svc.scene.tick_hz
        if svc.stats.ticks and age > limit:
            return False, f"tick loop stalled: last tick {age:.1f} s ago (limit {limit:.1f} s)"
        if svc.checkpoint_error is not None:
            return True, f"degraded tick {svc.tick} viewers {len(svc.viewers)}: {svc.checkpoint_error}"
        return True, f"ok tick {svc.tick} viewers {len(svc.viewers)}"

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT_S)
            if len(head) > MAX_REQUEST_BYTES:
                raise ValueError("request too large")
            parts = head.split(b"\r\n", 1)[0].split()
            method, path = (parts[0], parts[1].split(b"?")[0]) if len(parts) >= 2 else (b"", b"")
            if method not in (b"GET", b"HEAD"):
                status, body, ctype = "405 Method Not Allowed", b"only GET and HEAD\n", "text/plain"
            elif path == b"/healthz":
                ok, text = self.healthy()
                status, body, ctype = ("200 OK" if ok else "503 Service Unavailable"), (text + "\n").encode(), "text/plain"
            elif path == b"/metrics":
                status, body, ctype = "200 OK", generate_latest(self.registry), "text/plain; version=0.0.4"
            else:
                status, body, ctype = "404 Not Found", b"see /healthz and /metrics\n", "text/plain"
            allow = "Allow: GET, HEAD\r\n" if status.startswith("405") else ""
            # HEAD: the headers GET would get, Content-Length included, and no body (RFC 9110 9.3.2)
            writer.write(f"HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n{allow}"
                         f"Connection: close\r\n\r\n".encode() + (b"" if method == b"HEAD" else body))
            await writer.drain()
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ValueError, ConnectionError):
            pass
        finally:
            writer.close()
