"""``flatcloud bench fanout`` end to end on a tiny grid: both codecs measured through a relay, figures written as JSON."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("nats")


@pytest.mark.slow
def test_bench_fanout_measures_both_codecs_through_a_relay(tmp_path, capsys):
    from flatcloud.commands import main

    out = tmp_path / "fanout.json"
    assert main(["bench", "fanout", "--relays", "1", "--viewers", "3", "--seconds", "1", "--codec", "both", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["codecs"] == ["atlas", "cells"]
    rows = {r["codec"]: r for r in report["results"]}
    assert set(rows) == {"atlas", "cells"} and all(r["relays"] == 1 and r["viewers"] == 3 for r in rows.values())
    for r in rows.values():
        assert r["ticks"] > 0 and r["delivered"] > 0 and r["latency_p50_ms"] > 0
        assert set(r["published_bytes_per_tick_by_codec"]) == {"atlas", "cells"}    # the origin publishes both either way
    # a cell viewer is sent the cell codec's frames: far fewer bytes than an atlas viewer on the built-in scene
    assert rows["cells"]["sink_bytes_per_tick"] < rows["atlas"]["sink_bytes_per_tick"]
    table = capsys.readouterr().out
    assert any(line.split()[:3] == ["codec", "relays", "viewers"] for line in table.splitlines())


def test_bench_fanout_refuses_an_unknown_codec(capsys):
    from flatcloud.commands import main

    assert main(["bench", "fanout", "--codec", "v1"]) == 2
    assert "--codec" in capsys.readouterr().err


def test_the_sink_reports_viewers_it_could_not_keep_instead_of_hanging(capsys):
    from flatcloud.commands import main

    assert main(["bench", "fanout", "--codec", "cells", "--sink", "ws://127.0.0.1:1", "2", "0.1"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report == {"failed": "2 of 2 viewers lost before the window opened"}
