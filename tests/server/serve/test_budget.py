"""Per-connection budgets and the log budget, on a fake clock."""

from __future__ import annotations

import logging

import pytest

from flatcloud.server.serve.budget import LogBudget, TokenBucket, printable


class Clock:
    def __init__(self) -> None:
        self.t = 64.0

    def __call__(self) -> float:
        return self.t


def test_bucket_allows_the_burst_then_the_rate():
    clock = Clock()
    b = TokenBucket(rate=8, burst=5, clock=clock)
    assert [b.take() for _ in range(6)] == [True] * 5 + [False]
    clock.t += 0.125                     # one token back
    assert b.take() and not b.take()
    clock.t += 60                        # refills to the burst, never past it
    assert sum(b.take() for _ in range(20)) == 5


def test_bucket_takes_sizes():
    clock = Clock()
    b = TokenBucket(rate=1000, burst=4096, clock=clock)
    assert b.take(4000) and not b.take(200)
    clock.t += 0.2
    assert b.take(200)


@pytest.mark.parametrize("rate,burst", [(0, 5), (-1, 5), (1, 0), (float("nan"), 5)])
def test_bucket_refuses_nonsense(rate, burst):
    with pytest.raises(ValueError, match="budget"):
        TokenBucket(rate, burst)


def test_log_budget_suppresses_and_reports(caplog):
    clock = Clock()
    lb = LogBudget(logging.getLogger("flatcloud.test"), lines=3, window_s=10, clock=clock)
    with caplog.at_level(logging.INFO, logger="flatcloud.test"):
        for i in range(50):
            lb.info("keyframe", "request %d", i)
        assert [r.getMessage() for r in caplog.records] == ["request 0", "request 1", "request 2"]
        clock.t += 11
        lb.info("keyframe", "request %d", 99)
    messages = [r.getMessage() for r in caplog.records]
    assert messages[3].startswith("(47 more 'keyframe' lines suppressed") and messages[4] == "request 99"


def test_log_budget_flush(caplog):
    lb = LogBudget(logging.getLogger("flatcloud.test"), lines=1, clock=Clock())
    with caplog.at_level(logging.INFO, logger="flatcloud.test"):
        lb.info("a", "x")
        lb.info("a", "y")
        lb.flush()
    assert [r.getMessage() for r in caplog.records][-1].startswith("(1 more 'a' lines suppressed")


def test_printable_escapes_newlines_and_bounds_length():
    assert printable("hash mismatch\n2026-01-01 flatcloud.server INFO forged") == "hash mismatch\\n2026-01-01 flatcloud.server INFO forged"
    assert "\n" not in printable("a\r\nb\x1b[31m")
    assert len(printable("x" * 1000, limit=50)) == 51


def test_keyed_buckets_forget_the_least_recently_seen_key_first():
    from flatcloud.server.serve.budget import KeyedBuckets

    now = [0.0]
    buckets = KeyedBuckets(rate=1.0, burst=2, keys=2, clock=lambda: now[0])
    assert [buckets.take("a") for _ in range(3)] == [True, True, False]
    assert buckets.take("b") and buckets.take("a") is False     # a is still remembered: still empty
    buckets.take("c")                                           # three keys: b, seen least recently, is forgotten
    assert list(buckets._buckets) == ["a", "c"]
    now[0] += 1.0
    assert buckets.take("a") and not buckets.take("a")
