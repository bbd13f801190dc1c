"""Helpers for tests and benchmarks that start real components: a local nats-server, for ours and for users' tests."""
