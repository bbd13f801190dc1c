"""The fan-out tests' fixtures: a nats-server of their own, started and stopped around each test."""

from __future__ import annotations

import pytest

pytest.importorskip("nats")

from flatcloud.testing.nats import LocalNatsServer  # noqa: E402


@pytest.fixture
def nats_server(tmp_path):
    server = LocalNatsServer(tmp_path / "nats").start()
    yield server
    server.stop()
