"""Operations: /healthz, /metrics, JSON logs, and the docker files' entry points."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
import yaml

from flatcloud.commands import build_parser
from helpers import ROOT, start_daemon



def test_healthz_and_metrics_of_a_running_daemon(tmp_path):
    log = tmp_path / "server.log"
    server, (ws_port, ops_port) = start_daemon(tmp_path, "--port", "0", "--ops-port", "0", "--log-format", "json", log=open(log, "w"))
    try:
        watch = subprocess.run([sys.executable, "-m", "flatcloud", "watch", f"ws://127.0.0.1:{ws_port}", "--ticks", "10", "--quiet",
                                "--no-reconnect"], capture_output=True, text=True, timeout=60)
        assert watch.returncode == 0
        health = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/healthz", timeout=10)
        assert health.status == 200 and health.read().startswith(b"ok tick")
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/metrics", timeout=10).read().decode()
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(f"http://127.0.0.1:{ops_port}/nothing", timeout=10)
        assert info.value.code == 404
        # HEAD: GET's status and headers, no body; other methods: 405 naming the allowed ones
        head = _raw(ops_port, b"HEAD /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        status, _, rest = head.partition(b"\r\n")
        headers, _, body = rest.partition(b"\r\n\r\n")
        assert status == b"HTTP/1.1 200 OK" and body == b"" and int(re.search(rb"Content-Length: (\d+)", headers)[1]) > 0
        post = _raw(ops_port, b"POST /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert post.startswith(b"HTTP/1.1 405") and b"Allow: GET, HEAD" in post
    finally:
        server.terminate()
        server.wait(timeout=30)

    def value(name, labels=""):
        m = re.search(rf"^{name}{re.escape(labels)} (\S+)$", metrics, re.MULTILINE)
        assert m, f"{name}{labels} missing from /metrics"
        return float(m.group(1))

    assert value("flatcloud_ticks_total") >= 10
    assert value("flatcloud_connections_total") == 1
    assert value("flatcloud_bytes_sent_total") > 1000
    assert value("flatcloud_stage_launches_total", '{stage="growth"}') >= 10
    assert value("flatcloud_tick_seconds_quantile", '{quantile="0.5"}') > 0
    for name in ("flatcloud_viewers", "flatcloud_frames_skipped_total", "flatcloud_resyncs_total", "flatcloud_encodes_total",
                 "flatcloud_tick_overruns_total", "flatcloud_keyframes_sent_total"):
        value(name)
    lines = [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
    assert any("viewer 'watch' connected" in e["msg"] for e in lines)
    assert all({"ts", "level", "logger", "msg"} <= set(e) for e in lines)


def _raw(port: int, request: bytes) -> bytes:
    """The whole response to one raw HTTP request (the server closes the connection)."""
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        out = b""
        while chunk := sock.recv(65536):
            out += chunk
    return out


def dockerfile(path: Path) -> list[tuple[str, str]]:
    """(instruction, argument) pairs with continuation lines joined; refuses unknown instructions."""
    known = {"FROM", "RUN", "CMD", "LABEL", "EXPOSE", "ENV", "ADD", "COPY", "ENTRYPOINT", "VOLUME", "USER", "WORKDIR", "ARG",
             "STOPSIGNAL", "HEALTHCHECK", "SHELL"}
    out, pending = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        pending += line.rstrip("\\").strip() + " "
        if line.endswith("\\"):
            continue
        instr, _, arg = pending.strip().partition(" ")
        assert instr.upper() in known and instr == instr.upper(), f"{path.name}: unknown or lowercase instruction {instr}"
        out.append((instr, arg.strip()))
        pending = ""
    assert out[0][0] in ("FROM", "ARG"), f"{path.name} must start with FROM"
    return out


@pytest.mark.parametrize("name", ["Dockerfile.server", "Dockerfile.viewer"])
def test_dockerfiles_lint_and_run_commands_the_tests_exercise(name):
    steps = dockerfile(ROOT / "docker" / name)
    instrs = dict(steps)
    entry = json.loads(instrs["ENTRYPOINT"])
    cmd = json.loads(instrs["CMD"])
    assert entry == ["flatcloud"]
    build_parser().parse_args(cmd)                 # the image runs a command line the CLI accepts
    assert "USER" in instrs and instrs["USER"] != "root"
    for src in (a.split()[0] for i, a in steps if i == "COPY" and not a.startswith("--")):
        assert (ROOT / src).exists(), f"{name} copies {src}, which is not in the repository"


@pytest.mark.parametrize("name", ["Dockerfile.server", "Dockerfile.viewer"])
def test_the_images_install_a_wheel_that_carries_the_page_built_in_its_own_stage(name):
    steps = dockerfile(ROOT / "docker" / name)
    stages = [i for i, (instr, _) in enumerate(steps) if instr == "FROM"]
    assert [steps[i][1] for i in stages] == ["node:20-slim AS page", "python:3.11-slim"]
    page, python = steps[stages[0]:stages[1]], steps[stages[1]:]
    assert ("RUN", "node build.mjs") in page and ("COPY", "client/web/src src") in page
    copied = python.index(("COPY", "--from=page /web/dist client/web/dist"))
    installed = next(i for i, (instr, arg) in enumerate(python) if instr == "RUN" and "pip install" in arg)
    assert copied < installed and "-e" not in python[installed][1].split()      # a wheel, not an editable install


def test_compose_file_runs_a_server_and_two_viewers():
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"server", "viewer-a", "viewer-b"} <= set(services)
    parser = build_parser()
    for name, svc in services.items():
        assert svc["build"]["context"] == ".." and (ROOT / svc["build"]["dockerfile"]).exists()   # context: the repository root
        if "entrypoint" in svc:         # nats: nats-server from the image (tests/server/fanout/test_relay_ring.py checks it)
            continue
        parser.parse_args(svc["command"])
        if name.startswith("viewer"):
            assert any("ws://server:8765" in part for part in svc["command"])
            assert svc["depends_on"]["server"]["condition"] == "service_healthy"
    assert services["server"]["healthcheck"]["test"][0] == "CMD"
