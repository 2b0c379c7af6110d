"""Smoke test of ``benchmarks/bench_defended.py`` on a tiny budget (no wall-clock time is asserted)."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_defended.py"


@pytest.mark.sumo
def test_tiny_run_writes_both_episodes_and_their_ratios(tmp_path):
    out = tmp_path / "bench.md"
    main = runpy.run_path(str(BENCH), run_name="bench_defended")["main"]
    result = main(["--scenario", "grid2x2", "--seconds", "45", "--repeats", "2", "--out", str(out)])
    assert json.loads(out.with_suffix(".json").read_text())["median"] == result["median"]
    assert [r["first"] for r in result["repeats"]] == ["undefended", "defended"]
    for r in result["repeats"]:
        assert r["undefended"]["decisions"] == r["defended"]["decisions"] == 3
        assert r["undefended"]["sumo_steps"] == r["defended"]["sumo_steps"] == 45
        assert r["undefended"]["defense_wall_s"] == 0.0 < r["defended"]["defense_wall_s"]
        assert r["undefended"]["probe_wall_s"] == 0.0 < r["defended"]["probe_wall_s"]
        assert r["defended"]["decisions_changed"] is not None and r["undefended"]["decisions_changed"] is None
    assert result["same_metrics_every_repeat"]
    text = out.read_text()
    assert "Made by: `python benchmarks/bench_defended.py --scenario grid2x2 --seconds 45" in text
    assert "| median |" in text and "| outside the env |" in text
