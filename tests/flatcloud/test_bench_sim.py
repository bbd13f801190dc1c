"""``flatcloud bench sim`` end to end on a tiny non-cube grid: the tables print and the JSON holds every figure."""

from __future__ import annotations

import json

from flatcloud.commands import main


def test_bench_sim_measures_a_non_cube_grid_and_each_effect_against_the_full_tick(tmp_path, capsys):
    out = tmp_path / "sim.json"
    assert main(["bench", "sim", "--sizes", "24x16x8", "--ticks", "4", "--warmup", "3", "--reference-ticks", "1",
                 "--rounds", "2", "--spread", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "24×16×8" in printed and "alternated 2 times" in printed
    (r,) = json.loads(out.read_text())["results"]
    assert r["size"] == [24, 16, 8] and r["cells"] == 24 * 16 * 8
    assert set(r["effects_off"]) == {"growth", "extinction", "supply", "wind", "smoothing"}
    for off in r["effects_off"].values():                 # one full-tick median, from the same rounds, for every effect
        assert off["tick_ms"] > 0 and off["saved_ms"] == off["full_tick_ms"] - off["tick_ms"]
    assert len({off["full_tick_ms"] for off in r["effects_off"].values()}) == 1
    assert set(r["automaton_variants"]) == {"fused", "words", "separate"} and r["spread"]["spread"] == 2
    assert set(r["draws_variants"]) == {"vector", "scalar"} and "FLATCLOUD_DRAWS" in printed
    assert all(v["tick_ms"] > 0 for v in r["draws_variants"].values())
    assert r["opencl_tick_ms"] > 0 and r["numpy_tick_ms"] > 0 and r["times_floor"] > 0


def test_bench_startup_times_cold_and_warm_starts_with_and_without_the_guard(tmp_path, capsys):
    scene = tmp_path / "tiny.toml"
    scene.write_text("[grid]\nsize = [20, 12, 6]\n[sim]\nseed = 3\n")
    out = tmp_path / "startup.json"
    assert main(["bench", "startup", str(scene), "--rounds", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "guarded, warm" in printed and "tiny.toml" in printed
    (r,) = json.loads(out.read_text())["results"]
    assert set(r["median_s"]) == {"in-process, cold", "guarded, cold", "guarded, warm"}
    assert all(v > 0 for v in r["median_s"].values())


def test_revisions_bench_times_a_revision_beside_the_tree(tmp_path):
    """``python -m flatcloud.bench.revisions REV`` loads REV's proto/cells.py and proto/smoothing.py beside today's,
    and every case's outputs agree (HEAD against the tree: the same code, so only the plumbing is under test)."""
    import json

    from flatcloud.bench import revisions

    out = tmp_path / "revisions.json"
    assert revisions.main(["HEAD", "--rounds", "1", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    cases = {r["case"] for r in report["results"]}
    assert len(report["results"]) == 3 * len(revisions.DECODE_CASES) + len(revisions.SMOOTHING_CASES)
    assert any(c.startswith("decode SPLIT") for c in cases) and any(c.startswith("viewer tick") for c in cases)
    assert all(r["rev_ms"] > 0 and r["now_ms"] > 0 for r in report["results"])
